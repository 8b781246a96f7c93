"""The Dockerfiles: entrypoints, health checks, users, pip layers and what each image installs."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.docker.helpers import (
    DOCKERFILES,
    GRPC_PORT,
    HTTP_PORT,
    ROOT,
    SERVER_DOCKERFILE,
    TRAINER_DOCKERFILE,
    build_args,
    env_of,
    exec_form,
    extras_installed,
    final_stage,
    healthcheck_cmd,
    only,
    packages_named,
    parse_dockerfile,
    pinned,
    pip_installs,
    shell_commands,
    stages,
)


def test_the_server_entrypoint_is_the_readme_command() -> None:
    final = final_stage(SERVER_DOCKERFILE)
    assert exec_form(only(final, "ENTRYPOINT")) == ["mp-rbfn", "serve"]
    assert ".venv/bin/mp-rbfn serve" in (ROOT / "README.md").read_text()
    assert only(final, "STOPSIGNAL").args == "SIGTERM"
    assert set(map(int, only(final, "EXPOSE").args.split())) == {HTTP_PORT, GRPC_PORT}


def test_the_server_healthcheck_asks_for_readiness() -> None:
    """The command the image runs; tests/service/test_healthcheck.py runs it against real servers (TLS, token)."""
    from mp_rbfn.service.healthcheck import READY_PATH

    assert healthcheck_cmd(SERVER_DOCKERFILE) == ["python", "-m", "mp_rbfn.service.healthcheck"]  # no curl in slim
    assert f'"{READY_PATH}"' in (ROOT / "mp_rbfn" / "service" / "transports" / "rest_v2.py").read_text()


def test_the_trainer_image() -> None:
    final = final_stage(TRAINER_DOCKERFILE)
    assert exec_form(only(final, "ENTRYPOINT")) == ["mp-rbfn"]
    assert only(final, "WORKDIR").args == "/work"
    assert set(exec_form(only(final, "VOLUME"))) == {"/work/data", "/srv/models"}


@pytest.mark.parametrize("path", DOCKERFILES, ids=lambda p: p.name)
def test_both_images_run_as_the_same_non_root_user_with_the_default_model(path: Path) -> None:
    instructions = parse_dockerfile(path)
    bases = {i.args.split()[0] for i in instructions if i.keyword == "FROM"}
    assert len(bases) == 1 and re.fullmatch(r"python:3\.11[\w.-]*-slim[\w.-]*", bases.pop())  # venv's interpreter
    assert stages(path)[-1] != stages(path)[0]  # multi-stage
    final = final_stage(path)
    user = only(final, "USER").args
    assert user == "10001:10001", "non-root, and the same uid in both images (they share the models volume)"
    assert any(i.keyword == "COPY" and i.args.split()[-2:] == ["models/", "/srv/models/"]
               and "--chown=10001:10001" in i.args for i in final)  # fmt: skip
    volume = next(n for n, i in enumerate(final) if i.keyword == "VOLUME")
    copy = next(n for n, i in enumerate(final) if i.keyword == "COPY" and "/srv/models" in i.args)
    assert copy < volume  # content of a VOLUME is fixed where it is declared
    assert env_of(final)["MPRBFN_MODELS_DIR"] == "/srv/models" and "/srv/models" in exec_form(only(final, "VOLUME"))
    if path == SERVER_DOCKERFILE:  # the server's default is loopback; its image sets its own bind
        assert env_of(final)["MPRBFN_HOST"] == "0.0.0.0"
    assert any(i.keyword == "COPY" and i.args == "--from=builder /opt/venv /opt/venv" for i in final)
    assert env_of(final)["PATH"].startswith("/opt/venv/bin:")
    assert (ROOT / "models").is_dir() and list((ROOT / "models").glob("*/*/manifest.json")), "no default model"


@pytest.mark.parametrize("path", DOCKERFILES, ids=lambda p: p.name)
def test_pip_installs_use_the_constraints_and_the_dependency_layer_comes_first(path: Path) -> None:
    installs = pip_installs(path)
    for install in installs:
        assert "--no-cache-dir" in install.flags
        if install.targets == [t for t in install.targets if t.startswith("pip==")] and "-r" not in install.options:
            continue  # pip itself
        if any(t.endswith(".whl") for t in install.targets):
            assert "--no-deps" in install.flags, "the project's dependencies come from the dependency layer"
        else:
            assert install.options.get("-c") == ["constraints.txt"]
    builder = [i for i in parse_dockerfile(path) if i.stage == stages(path)[0]]
    position = {i.args.split()[0]: n for n, i in enumerate(builder) if i.keyword == "COPY"}
    deps = next(n for n, i in enumerate(builder) if i.keyword == "RUN" and "requirements.py" in i.args)
    wheel = next(n for n, i in enumerate(builder) if i.keyword == "RUN" and "pip wheel" in i.args)
    assert position["pyproject.toml"] < deps < position["mp_rbfn/"] < wheel
    wheel_cmd = next(w for w in shell_commands(path) if w[:2] == ["pip", "wheel"])
    assert "--no-deps" in wheel_cmd
    helper = next(i.args.split()[0] for i in builder if i.keyword == "COPY" and "requirements.py" in i.args)
    assert (ROOT / helper).is_file()


def test_the_server_image_installs_only_the_serve_extra() -> None:
    assert extras_installed(SERVER_DOCKERFILE) == {"serve"}
    assert packages_named(SERVER_DOCKERFILE) <= {"pip"}
    text = "\n".join(i.args for i in parse_dockerfile(SERVER_DOCKERFILE) if i.keyword == "RUN" and "pip " in i.args)
    assert not re.search(r"\b(torch|casadi)\b", text.replace("'torch', 'casadi'", ""))


def test_the_trainer_image_installs_the_pinned_cpu_torch_first() -> None:
    """torch's source is a build arg: PyPI's CUDA build can never be picked (no PyPI index in either form)."""
    assert extras_installed(TRAINER_DOCKERFILE) == {"train", "serve"}  # serve: the CLI's settings, publish's parity
    assert packages_named(TRAINER_DOCKERFILE) == {"pip", "torch"}
    installs = pip_installs(TRAINER_DOCKERFILE)
    torch = [n for n, i in enumerate(installs) if any(t.startswith("torch") for t in i.targets)]
    assert len(torch) == 2, "one install from find-links, the other from the index"
    by_links, by_index = (installs[n] for n in torch)
    for install in (by_index, by_links):
        assert install.targets == [pinned("torch")] and install.options["-c"] == ["constraints.txt"]
    args = build_args(TRAINER_DOCKERFILE)
    assert by_index.options["--index-url"] == ["$TORCH_INDEX_URL"]
    assert args["TORCH_INDEX_URL"] == "https://download.pytorch.org/whl/cpu"  # the default: PyTorch's CPU index
    assert by_links.options["--find-links"] == ["$TORCH_FIND_LINKS"] and "--no-index" in by_links.flags
    assert "--no-deps" in by_links.flags  # a wheel directory need hold torch only; its dependencies come next
    assert args["TORCH_FIND_LINKS"] == ""  # the alternative, off by default
    text = TRAINER_DOCKERFILE.read_text()
    assert 'if [ -n "$TORCH_FIND_LINKS" ]; then' in text
    assert max(torch) < next(n for n, i in enumerate(installs) if "-r" in i.options)
