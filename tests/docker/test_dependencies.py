"""The extras provide every module each image imports, and the serve extra pulls in no torch or casadi."""

from __future__ import annotations

import re
import tomllib

from tests.docker.helpers import (
    HEAVY,
    ROOT,
    closure,
    docker_requirements,
    hand_written,
    missing_distributions,
    third_party_imports,
)


def test_the_serve_extra_pulls_in_no_torch_or_casadi() -> None:
    optional = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    serve = docker_requirements("serve")
    assert set(serve) >= set(optional["serve"])
    assert not {re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower() for r in serve} & HEAVY
    assert not closure(serve) & HEAVY  # nor through their dependencies (as installed here)


def test_the_serve_extra_provides_every_module_the_server_image_imports() -> None:
    """What `mp-rbfn serve` / `predict` import (service/, mp_rbfn/, and the training CLI modules the parser
    loads) must come from the base dependencies and the serve extra, or the server image cannot start."""
    server = [ROOT / "mp_rbfn" / "__init__.py", ROOT / "mp_rbfn" / "cli.py"]
    modules = third_party_imports(hand_written("mp_rbfn/kernel") + hand_written("mp_rbfn/service") + server)
    training_cli = [ROOT / "mp_rbfn" / "training" / "cli.py", ROOT / "mp_rbfn" / "training" / "cli_model.py"]
    modules |= third_party_imports(training_cli, True)
    missing = missing_distributions(modules, closure(docker_requirements("serve")))
    assert not missing, f"imported by the server but not in pyproject.toml's dependencies or serve extra: {missing}"


def test_the_trainer_extras_provide_every_module_the_trainer_image_imports() -> None:
    not_planner = [p for p in hand_written("mp_rbfn") if "planner" not in p.relative_to(ROOT).parts]
    modules = third_party_imports(not_planner)
    missing = missing_distributions(modules, closure(docker_requirements("serve", "train")))
    assert not missing, f"imported but not in pyproject.toml's dependencies, serve or train extras: {missing}"
