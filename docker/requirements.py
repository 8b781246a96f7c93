"""Print mp-rbfn's dependencies, plus those of the given extras, one requirement a line (for ``pip install -r``).

The images install the dependencies in a layer of their own, from pyproject.toml alone, before the
source is copied, so a change to the code does not reinstall them::

    python requirements.py --pyproject pyproject.toml serve > /tmp/requirements.txt
    pip install -c constraints.txt -r /tmp/requirements.txt

Standard library only (the images run it before anything is installed).
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path


def requirements(pyproject: Path, extras: list[str]) -> list[str]:
    """The ``[project]`` dependencies followed by those of each extra, in order, without repeats."""
    project = tomllib.loads(pyproject.read_text())["project"]
    optional = project.get("optional-dependencies", {})
    unknown = [e for e in extras if e not in optional]
    if unknown:
        raise SystemExit(f"unknown extra(s) {', '.join(unknown)}; pyproject.toml has {', '.join(sorted(optional))}")
    found = list(project.get("dependencies", []))
    for extra in extras:
        found += optional[extra]
    return list(dict.fromkeys(found))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--pyproject", type=Path, default=Path("pyproject.toml"), help="default: ./pyproject.toml")
    parser.add_argument("extras", nargs="*", help="extras of [project.optional-dependencies]")
    args = parser.parse_args(argv)
    print("\n".join(requirements(args.pyproject, args.extras)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
