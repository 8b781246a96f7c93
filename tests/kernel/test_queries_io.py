"""Query files (.npy, .csv): what they accept, and each refusal named with the file and the row."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mp_rbfn.kernel.errors import InvalidQueryError
from mp_rbfn.kernel.queries_io import load_queries


def write(tmp_path: Path, name: str, text: str | bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(text.encode() if isinstance(text, str) else text)
    return path


def test_csv_with_header_comments_and_blank_lines(tmp_path: Path) -> None:
    path = write(tmp_path, "q.CSV", "# queries\nv0,delta0,xf,yf,thetaf\n\n10, 0, 30, 2, 0.16  # one\n 5,0.1,20,-1,0\n")
    got = load_queries(path)
    assert got.dtype == np.float64 and got.tolist() == [[10, 0, 30, 2, 0.16], [5, 0.1, 20, -1, 0]]


def test_csv_without_header_keeps_its_first_row(tmp_path: Path) -> None:
    assert load_queries(write(tmp_path, "q.csv", "1,0,2,3,0\n")).tolist() == [[1, 0, 2, 3, 0]]
    # a header with one numeric cell is data: and then not numeric
    with pytest.raises(InvalidQueryError, match="data row 1 is not numeric: 'v0,1,xf,yf,thetaf'"):
        load_queries(write(tmp_path, "h.csv", "v0,1,xf,yf,thetaf\n1,0,2,3,0\n"))


def test_csv_separated_by_spaces_or_tabs(tmp_path: Path) -> None:
    """Issue 26: a file of ``10 0 30 2 0.16`` lines was taken for one header line and said "no queries in file"."""
    path = write(tmp_path, "q.csv", "v0 delta0 xf yf thetaf\n10 0 30 2 0.16\n5\t0.1  20\t-1 0\n")
    assert load_queries(path).tolist() == [[10, 0, 30, 2, 0.16], [5, 0.1, 20, -1, 0]]
    with pytest.raises(InvalidQueryError, match="data row 1 has 4 values, expected 5: '10 0 30 2'"):
        load_queries(write(tmp_path, "s.csv", "10 0 30 2\n"))


def test_npy_any_case_suffix(tmp_path: Path) -> None:
    path = tmp_path / "q.NPY"
    with path.open("wb") as fh:
        np.save(fh, np.array([[1, 0, 2, 3, 0]], dtype=np.float32))
    got = load_queries(path)
    assert got.dtype == np.float64 and got.shape == (1, 5)


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("q.csv", "# nothing\n\n", "no queries in file"),
        ("q.csv", "v0,delta0,xf,yf,thetaf\n", "no queries in file"),
        ("q.csv", "1,0,2,3,0\n1,0,2,x,0\n", r"data row 2 is not numeric: '1,0,2,x,0'"),
        ("q.csv", "1,0,2,3,0\n1,0,2,3\n", "data row 2 has 4 values, expected 5: '1,0,2,3'"),
        ("q.csv", b"\xff\xfe\x00bad", "not a text CSV file"),
        ("q.csv", "1,0,2,3,0\n-1,0,2,3,0\n", "query 1: v0 = -1.0 m/s is negative"),
        ("q.npy", b"not an array", "not a readable .npy array"),
        ("q.txt", "1,0,2,3,0\n", "unsupported file type '.txt' .use .npy or .csv."),
    ],
)
def test_bad_files_are_named(tmp_path: Path, name: str, content: str | bytes, message: str) -> None:
    path = write(tmp_path, name, content)
    with pytest.raises(InvalidQueryError, match=message) as err:
        load_queries(path)
    assert str(err.value).startswith(f"{path}: ")


def test_a_missing_file_and_a_directory(tmp_path: Path) -> None:
    with pytest.raises(InvalidQueryError, match="no such file"):
        load_queries(tmp_path / "missing.csv")
    (tmp_path / "dir.csv").mkdir()
    with pytest.raises(InvalidQueryError, match="no such file"):
        load_queries(tmp_path / "dir.csv")


def test_npy_of_the_wrong_shape(tmp_path: Path) -> None:
    path = tmp_path / "q.npy"
    np.save(path, np.zeros((2, 4)))
    with pytest.raises(InvalidQueryError, match=r"got \[2, 4\]"):
        load_queries(path)


def test_everything_after_the_first_hash_is_a_comment(tmp_path: Path) -> None:
    path = write(tmp_path, "q.csv", "1,0,2,3,0 # a comment # with a second hash\n")
    assert load_queries(path).tolist() == [[1, 0, 2, 3, 0]]
