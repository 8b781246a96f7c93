"""The inference core and the REST app in process (no sockets): the one door every transport goes through.

The real-server tests (test_rest.py, test_grpc.py) show the same behaviour over the wire; these pin the
core's own contract and let a failure point at the core rather than at a transport.
"""

from __future__ import annotations

import asyncio
import itertools
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import onnxruntime as ort
import pytest

from mp_rbfn.kernel.errors import InvalidQueryError, ModelNotFoundError
from mp_rbfn.service.core.dataplane import InferenceCore
from mp_rbfn.service.core.geometry import GridSpec
from mp_rbfn.service.settings import ServeSettings
from mp_rbfn.service.transports.rest import create_app
from tests.service.conftest import MODEL, publish_small, sample_queries


@pytest.fixture(scope="module")
def registry(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("core-models")
    publish_small(root, seed=3)
    publish_small(root, seed=4)
    return root


def run_with_core(registry: Path, body: object) -> object:
    """Start a core on ``registry``, run ``await body(core)``, drain it."""

    async def main() -> object:
        core = InferenceCore(ServeSettings.load(models_dir=registry, threads=1))
        await core.start()
        try:
            return await body(core)  # type: ignore[operator]
        finally:
            await core.drain(1.0)

    return asyncio.run(main())


def test_the_core_serves_every_version_and_matches_bare_onnxruntime(registry: Path) -> None:
    queries = sample_queries(40, seed=5)

    async def body(core: InferenceCore) -> None:
        assert core.ready and core.versions(MODEL) == [1, 2]
        assert core.resolve(MODEL) == (MODEL, 2)
        for version in (1, 2):
            got = await core.predict(queries, version=version)
            bare = ort.InferenceSession(str(registry / MODEL / str(version) / "model.onnx"))
            np.testing.assert_allclose(got.trajectories, bare.run(None, {"queries": queries})[0], atol=1e-6)
        described = core.describe_model(MODEL)
        assert described["versions"] == [1, 2] and described["newest"] == 2
        with pytest.raises(ModelNotFoundError):
            core.resolve("no-such-model")
        with pytest.raises(InvalidQueryError, match="v0"):
            await core.predict([[-1.0, 0.0, 10.0, 0.0, 0.0]])

    run_with_core(registry, body)


def test_the_core_builds_a_grid_inside_the_domain(registry: Path) -> None:
    async def body(core: InferenceCore) -> None:
        result = await core.predict_grid(GridSpec(v0=10.0, delta0=0.0))
        assert len(result.queries) > 100 and result.in_domain.all()
        assert result.trajectories.shape == (len(result.queries), 31, 5)

    run_with_core(registry, body)


def test_the_rest_app_in_process_maps_domain_errors_once(registry: Path) -> None:
    async def body(core: InferenceCore) -> None:
        transport = httpx.ASGITransport(app=create_app(core))
        async with httpx.AsyncClient(transport=transport, base_url="http://app") as client:
            ok = await client.post("/v1/trajectories", json={"queries": [[10, 0, 30, 2, 0.16]]})
            assert ok.status_code == 200 and ok.json()["version"] == 2
            bad = await client.post("/v1/trajectories", json={"queries": [[10, 0, 30, 2]]})
            assert bad.status_code == 400
            assert "takes 5 fields (v0, delta0, xf, yf, thetaf), got 4" in bad.json()["error"]
            missing = await client.get("/v1/models/nope")
            assert missing.status_code == 404 and "nope" in missing.json()["error"]
            ready = await client.get("/v2/health/ready")
            assert ready.status_code == 200

    run_with_core(registry, body)


def test_in_domain_follows_the_training_data_support(tmp_path: Path) -> None:
    """A manifest with rule data-support-v1: in_domain is false where the training data had no such start
    steering at that speed, or where an end pose lies outside the data's extent, though the annulus holds it."""
    import json

    from mp_rbfn.kernel.contract import steering_support
    from mp_rbfn.service.registry import publish
    from tests.service.conftest import small_model_onnx

    train = np.array([[v, d, 20.0, 0.0, 0.0] for v in (4.0, 4.2, 15.0, 15.3) for d in (-0.3, 0.0, 0.3)])
    train[6:, 1] = 0.0  # at 15 m/s the data only start straight
    domain = {
        "rule": "data-support-v1",
        "steering_support": steering_support(train),
        "data_extent": {"v0": [0.0, 28.0], "delta0": [-0.3, 0.3], "xf": [-5.0, 60.0], "yf": [-20.0, 20.0],
                        "thetaf": [-1.6, 1.6]},
    }  # fmt: skip
    manifest = json.loads(json.dumps({
        "architecture": {}, "time_grid_s": [], "state_order": [], "vehicle": {}, "ocp_weights": {},
        "training_data": {}, "metrics": {}, "training_time_s": 0.0, "library_versions": {}, "input_domain": domain,
    }))  # fmt: skip
    publish(tmp_path, MODEL, small_model_onnx(7), manifest)
    queries = [
        [4.1, 0.2, 20.0, 1.0, 0.1],  # steering covered at 4 m/s
        [15.1, 0.005, 40.0, 1.0, 0.0],  # straight start at 15 m/s: covered (margin 0.01 rad)
        [15.1, 0.1, 40.0, 1.0, 0.0],  # steered start at 15 m/s: never in the data
        [15.1, 0.0, 70.0, 1.0, 0.0],  # xf beyond the data's extent (inside the annulus)
        [9.0, 0.0, 25.0, 0.0, 0.0],  # no data at 9 m/s
    ]

    async def body(core: InferenceCore) -> None:
        got = await core.predict(queries)
        assert got.in_domain.tolist() == [True, True, False, False, False]

    run_with_core(tmp_path, body)


def test_large_batches_are_split_across_threads_with_the_same_answers(registry: Path) -> None:
    """Batches of more than SPLIT_ROWS queries run their cache-sized slices on several threads of one one-thread
    session; the answer must not depend on the batch size, the slicing or the thread count."""
    import threading
    from unittest import mock

    from mp_rbfn.service.core.sessions import CACHE_SLICE_ROWS, SPLIT_ROWS, LoadedModel, split_threads
    from mp_rbfn.service.registry import Registry

    published = Registry(registry).load(MODEL, 2)
    two, one = LoadedModel.load(published, threads=2), LoadedModel.load(published, threads=1)
    bare = ort.InferenceSession(published.onnx_bytes)
    for n in (1, SPLIT_ROWS, 2 * SPLIT_ROWS - 1, 2 * SPLIT_ROWS, CACHE_SLICE_ROWS + 1, 3 * CACHE_SLICE_ROWS + 17):
        split = split_threads(n, 2) == 2
        assert split == (n >= 2 * SPLIT_ROWS)
        queries = sample_queries(n, seed=n)
        threads: list[tuple[str, int]] = []
        real = two.session.run
        # Split, each thread's first slice waits for the other thread's first: two threads ran at once.
        both = threading.Barrier(2, timeout=30) if split else None

        def spy(names: list[str], feeds: dict[str, np.ndarray], real: Any = real, seen: list[Any] = threads,
                both: threading.Barrier | None = both) -> Any:  # fmt: skip
            me = threading.current_thread().name
            first = all(name != me for name, _ in seen)
            seen.append((me, len(feeds["queries"])))
            if both is not None and first:
                both.wait()
            return real(names, feeds)

        with mock.patch.object(two.session, "run", side_effect=spy):
            got = two.run(queries)
        names = {name for name, _ in threads}
        assert sum(rows for _, rows in threads) == n and max(rows for _, rows in threads) <= CACHE_SLICE_ROWS
        assert len(names) == (2 if split else 1), (n, threads)
        expected = bare.run(None, {"queries": queries})[0]
        np.testing.assert_array_equal(got, expected)
        np.testing.assert_array_equal(one.run(queries), expected)


def test_a_failing_slice_stops_every_thread_and_is_raised(registry: Path) -> None:
    """One slice's onnxruntime error: the other threads take no new slice, the error reaches the caller, and no
    thread writes after the call returned."""
    import threading
    from unittest import mock

    from mp_rbfn.service.core.sessions import CACHE_SLICE_ROWS, LoadedModel
    from mp_rbfn.service.registry import Registry

    loaded = LoadedModel.load(Registry(registry).load(MODEL, 2), threads=2)
    real, calls, lock = loaded.session.run, [], threading.Lock()

    def flaky(names: list[str], feeds: dict[str, np.ndarray]) -> Any:
        with lock:
            calls.append(len(feeds["queries"]))
            if len(calls) == 3:
                raise RuntimeError("onnxruntime failed on this slice")
        return real(names, feeds)

    queries = sample_queries(40 * CACHE_SLICE_ROWS, seed=3)  # 40 slices
    with mock.patch.object(loaded.session, "run", side_effect=flaky), pytest.raises(RuntimeError, match="this slice"):
        loaded.run(queries)
    done = len(calls)
    assert done < 10, calls  # the others stopped at their next slice, not after all 40
    time.sleep(0.2)
    assert len(calls) == done  # nothing runs once the call has returned


def test_the_split_leaves_each_thread_enough_rows() -> None:
    from mp_rbfn.service.core.sessions import SPLIT_ROWS, split_threads

    assert split_threads(0, 2) == split_threads(2 * SPLIT_ROWS - 1, 2) == 1
    assert split_threads(2 * SPLIT_ROWS, 2) == 2
    assert split_threads(SPLIT_ROWS + 1, 64) == 1  # not 64 slices of one row on a many-core host
    assert split_threads(10 * SPLIT_ROWS, 64) == 10 and split_threads(10**6, 64) == 64


def test_slices_are_even_and_a_multiple_of_the_workers() -> None:
    from mp_rbfn.service.core.sessions import slice_bounds

    assert slice_bounds(600, 2, 256) == [(0, 150), (150, 300), (300, 450), (450, 600)]
    assert slice_bounds(100, 2, 256) == [(0, 50), (50, 100)]
    assert slice_bounds(100, 1, 256) == [(0, 100)]
    assert slice_bounds(0, 2, 256) == []
    for n, workers, most in ((13_000, 2, 256), (7, 3, 2), (513, 4, 128)):
        bounds = slice_bounds(n, workers, most)
        assert bounds[0][0] == 0 and bounds[-1][1] == n and len(bounds) % workers == 0
        assert all(b == c for (_, b), (c, _) in itertools.pairwise(bounds))
        sizes = [b - a for a, b in bounds]
        assert max(sizes) <= most and max(sizes) - min(sizes) <= 1


@pytest.mark.parametrize("n", [50, 1000])  # each value checked (small batches) and the one-pass sum (large)
def test_a_non_finite_answer_is_refused_naming_its_query(n: int) -> None:
    from mp_rbfn.service.core.dataplane import _FINITE_BY_VALUE, _check_finite

    assert (n * 155 <= _FINITE_BY_VALUE) == (n == 50)
    batch = sample_queries(n, seed=n)
    trajectories = np.ones((n, 31, 5), dtype=np.float32)
    violation = np.zeros(n, dtype=np.float32)
    _check_finite(batch, trajectories, violation)  # finite: no error
    for bad in (np.inf, np.nan, np.float32(3e38)):  # 3e38 twice: finite values whose sum overflows float32
        trajectories[:] = 1.0
        trajectories[n - 7, 12, 3] = bad
        trajectories[n - 7, 13, 3] = bad
        if np.isfinite(bad):
            _check_finite(batch, trajectories, violation)
            continue
        with pytest.raises(InvalidQueryError, match=f"query {n - 7} = "):
            _check_finite(batch, trajectories, violation)
    trajectories[:] = 1.0
    violation[3] = np.inf
    with pytest.raises(InvalidQueryError, match="query 3 = "):
        _check_finite(batch, trajectories, violation)
