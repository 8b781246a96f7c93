"""Models of different vehicle profiles served side by side (SPEC "Vehicle profiles"): each query is validated,
and its trust fields computed, against the answering model's own profile, which the metadata routes show.
Real server on loopback, real onnxruntime."""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import numpy as np
import pytest

from mp_rbfn.kernel.vehicle import PAPER, built_in
from mp_rbfn.service.clients.grpc_client import GrpcClient
from mp_rbfn.service.clients.rest_client import RestClient, ServiceError

from .conftest import CLASSIFIER, MODEL, Server, publish_classifier_small, publish_small, start_server

FORD = built_in("ford-escort")
FORD_MODEL = "mp-rbfn-ford-escort"


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    root = tmp_path_factory.mktemp("vehicle-models")
    publish_small(root, seed=3)  # mp-rbfn: no vehicle recorded, so paper
    publish_small(root, seed=3, name=FORD_MODEL, vehicle=FORD.as_dict())  # the same graph, the Ford's profile
    publish_classifier_small(root, seed=5)  # the paper's classifier: it must not serve the Ford
    server = start_server(root)
    yield server
    assert server.stop() == 0


def test_a_query_is_checked_against_the_answering_models_vehicle(srv: Server) -> None:
    steep = [2.0, 0.95, 5.0, 2.0, 0.5]  # |delta0| 0.95: within the paper's 1 rad, beyond the Ford's 0.91
    with RestClient(srv.http_url) as rest:
        paper = rest.predict([steep])
        assert paper.in_domain.tolist() == [True] and np.isfinite(paper.p_feasible).all()
        with pytest.raises(ServiceError, match=r"0\.91 rad of vehicle 'ford-escort'") as refused:
            rest.predict([steep], model=FORD_MODEL, strict=False)
        assert refused.value.status == 400
    with GrpcClient(srv.grpc_target) as client, pytest.raises(ServiceError, match="ford-escort") as grpc_refused:
        client.predict([steep], model=FORD_MODEL)
    assert grpc_refused.value.status == "INVALID_ARGUMENT"


def test_in_domain_and_kinematic_violation_use_the_models_vehicle(srv: Server) -> None:
    # v0 = 10, delta0 = 0.12: a_lat0 = 4.64 m/s^2 for the paper's 2.6 m wheelbase, 5.04 for the Ford's 2.39 m
    q = np.array([[10.0, 0.12, 25.0, 2.0, 0.2], [10.0, 0.0, 25.0, 1.0, 0.1]])
    with RestClient(srv.http_url) as rest:
        paper, ford = rest.predict(q), rest.predict(q, model=FORD_MODEL)
    assert paper.in_domain.tolist() == [True, True] and ford.in_domain.tolist() == [False, True]
    np.testing.assert_array_equal(paper.trajectories, ford.trajectories)  # the same graph ...
    assert not np.allclose(paper.kinematic_violation, ford.kinematic_violation)  # ... judged by other limits
    assert np.isnan(ford.p_feasible).all() and ford.feasibility is None  # no classifier of the Ford's data
    assert paper.feasibility is not None and paper.feasibility[0] == CLASSIFIER


def test_the_metadata_routes_name_the_profile_and_give_its_numbers(srv: Server) -> None:
    listed = {m["name"]: m for m in httpx.get(f"{srv.http_url}/v1/models").json()["models"]}
    assert listed[FORD_MODEL]["vehicle"] == FORD.as_dict() and listed[MODEL]["vehicle"] == PAPER.as_dict()
    described = httpx.get(f"{srv.http_url}/v1/models/{FORD_MODEL}").json()
    assert described["vehicle"]["name"] == "ford-escort" and described["vehicle"]["wheelbase_m"] == 2.39268
    oip = httpx.get(f"{srv.http_url}/v2/models/{FORD_MODEL}").json()["parameters"]
    assert oip["vehicle"] == "ford-escort" and oip["vehicle.delta_max_rad"] == 0.91
    with RestClient(srv.http_url) as rest, GrpcClient(srv.grpc_target) as client:
        assert rest.vehicle(FORD_MODEL) == FORD == client.vehicle(FORD_MODEL)
        assert rest.vehicle(MODEL) == PAPER == client.vehicle(MODEL)
