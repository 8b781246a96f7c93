"""Readers of the deployment files for the tests beside this module: Dockerfile and compose parsers, the
dependency closure of the extras, .dockerignore matching. Helpers only; the tests are in test_*.py."""

from __future__ import annotations

import importlib.metadata
import json
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from mp_rbfn.service.settings import ServeSettings

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
COMPOSE_FILE = DOCKER / "docker-compose.yml"
SERVER_DOCKERFILE = DOCKER / "server.Dockerfile"
TRAINER_DOCKERFILE = DOCKER / "trainer.Dockerfile"
DOCKERFILES = [SERVER_DOCKERFILE, TRAINER_DOCKERFILE]
HEAVY = {"torch", "casadi"}
FIRST_PARTY = {"mp_rbfn"}
PROFILES: dict[str, list[str]] = {
    "server": [],
    "trainer": ["train"],
    "dask-scheduler": ["distributed"],
    "dask-worker": ["distributed"],
    "trainer-distributed": ["distributed"],
    "server-replica": ["scale"],
    "nginx": ["scale"],
}
OUR_SERVICES = [name for name in PROFILES if name != "nginx"]  # nginx runs the stock nginx image
SERVERS = ["server", "server-replica"]
TRAINERS = ["trainer", "trainer-distributed"]


def default(field: str) -> Any:
    """A ServeSettings default (not an instance: that would read this process's MPRBFN_* environment)."""
    return ServeSettings.model_fields[field].default


HTTP_PORT, GRPC_PORT = default("http_port"), default("grpc_port")


@dataclass(frozen=True)
class Instruction:
    keyword: str
    args: str
    stage: str


def parse_dockerfile(path: Path) -> list[Instruction]:
    """Instructions with their continuation lines joined; comment lines (inside continuations too) dropped."""
    instructions: list[Instruction] = []
    stage, pending = "", ""
    for line in path.read_text().splitlines():
        if line.lstrip().startswith("#") or (not line.strip() and not pending):
            continue
        pending += line.rstrip()
        if pending.endswith("\\"):
            pending = pending[:-1] + " "
            continue
        keyword, _, args = pending.strip().partition(" ")
        keyword, args, pending = keyword.upper(), args.strip(), ""
        if keyword == "FROM":
            words = args.split()
            stage = words[2] if len(words) == 3 and words[1].upper() == "AS" else str(len(instructions))
        instructions.append(Instruction(keyword, args, stage))
    return instructions


def stages(path: Path) -> list[str]:
    return list(dict.fromkeys(i.stage for i in parse_dockerfile(path)))


def final_stage(path: Path) -> list[Instruction]:
    instructions = parse_dockerfile(path)
    return [i for i in instructions if i.stage == instructions[-1].stage]


def only(instructions: list[Instruction], keyword: str) -> Instruction:
    found = [i for i in instructions if i.keyword == keyword]
    assert len(found) == 1, f"expected one {keyword}, found {len(found)}"
    return found[0]


def exec_form(instruction: Instruction) -> list[str]:
    value = json.loads(instruction.args)
    assert isinstance(value, list) and all(isinstance(v, str) for v in value), instruction
    return value


def env_of(instructions: list[Instruction]) -> dict[str, str]:
    env: dict[str, str] = {}
    for i in instructions:
        if i.keyword == "ENV":
            env.update(word.split("=", 1) for word in shlex.split(i.args))  # type: ignore[misc]
    return env


def healthcheck_cmd(path: Path) -> list[str]:
    args = only(final_stage(path), "HEALTHCHECK").args
    assert " CMD " in f" {args} ", args
    return json.loads(args[args.index("CMD ") + 4 :])


SHELL_SEPARATORS = {";", "&&", "||", "|", "&"}
SHELL_KEYWORDS = {"if", "then", "else", "elif", "fi", "do", "done"}


def shell_commands(path: Path) -> list[list[str]]:
    """Every command of every RUN (split on &&, ||, ;, |; if/then/else/fi dropped), as words, redirections removed."""
    commands = []
    for i in parse_dockerfile(path):
        if i.keyword != "RUN":
            continue
        lexer = shlex.shlex(i.args, posix=True, punctuation_chars=";&|")
        lexer.whitespace_split = True
        words: list[str] = []
        for token in [*lexer, ";"]:
            if token not in SHELL_SEPARATORS:
                words.append(token)
                continue
            while words and words[0] in SHELL_KEYWORDS:
                words.pop(0)
            cut = [n for n, w in enumerate(words) if w.startswith(">")]
            words = words[: cut[0]] if cut else words
            if words:
                commands.append(words)
            words = []
    return commands


def build_args(path: Path) -> dict[str, str]:
    """ARG name -> default (empty when it has none)."""
    found = {}
    for i in parse_dockerfile(path):
        if i.keyword == "ARG":
            name, _, value = i.args.partition("=")
            found[name] = shlex.split(value)[0] if value.strip() else ""
    return found


VALUE_OPTIONS = {"-c", "--constraint", "-r", "--requirement", "--index-url", "-i", "--extra-index-url",
                 "--build-constraint", "-w", "--wheel-dir", "--find-links", "-f"}  # fmt: skip


@dataclass
class PipInstall:
    options: dict[str, list[str]]
    flags: set[str]
    targets: list[str]


def pip_installs(path: Path) -> list[PipInstall]:
    found = []
    for words in shell_commands(path):
        if words[:2] == ["pip", "install"] or words[:4] == ["python", "-m", "pip", "install"]:
            words = words[words.index("install") + 1 :]
            install = PipInstall({}, set(), [])
            it = iter(words)
            for word in it:
                name, eq, value = word.partition("=")
                if name in VALUE_OPTIONS:
                    install.options.setdefault(name, []).append(value if eq else next(it))
                elif word.startswith("-"):
                    install.flags.add(word)
                else:
                    install.targets.append(word)
            found.append(install)
    return found


def requirement_files(path: Path) -> dict[str, list[str]]:
    """Requirement files written by docker/requirements.py in the Dockerfile -> the extras they hold."""
    files = {}
    for i in parse_dockerfile(path):
        if i.keyword != "RUN":
            continue
        for part in i.args.split("&&"):
            m = re.fullmatch(r"\s*python3? (\S*requirements\.py)((?: [\w-]+)*) > (\S+)\s*", part)
            if m:
                files[m.group(3)] = m.group(2).split()
    return files


def extras_installed(path: Path) -> set[str]:
    files = requirement_files(path)
    extras: set[str] = set()
    for install in pip_installs(path):
        for req in install.options.get("-r", []):
            assert req in files, f"{path.name}: {req} is not written by docker/requirements.py"
            extras.update(files[req])
        for target in install.targets:
            m = re.fullmatch(r"\.\[([\w,-]+)\]", target)
            if m:
                extras.update(m.group(1).split(","))
    return extras


def packages_named(path: Path) -> set[str]:
    """Distributions named on pip install lines (wheels built from the project and `.` aside)."""
    names = set()
    for install in pip_installs(path):
        for target in install.targets:
            if target.endswith(".whl") or target == "." or target.startswith(".["):
                continue
            names.add(re.split(r"[<>=!~\[; ]", target, maxsplit=1)[0].lower())
    return names


def pinned(name: str) -> str:
    """constraints.txt's pin of ``name`` (``torch==2.13.0``)."""
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if re.match(rf"{re.escape(name)}\s*==", line):
            return line.split("#")[0].replace(" ", "")
    raise AssertionError(f"constraints.txt pins no {name}")


def service(compose: dict[str, Any], name: str) -> dict[str, Any]:
    return compose["services"][name]


def dockerfile_of(svc: dict[str, Any]) -> Path:
    build = svc["build"]
    return (COMPOSE_FILE.parent / build["context"] / build.get("dockerfile", "Dockerfile")).resolve()


def as_list(value: str | list[str] | None) -> list[str] | None:
    return shlex.split(value) if isinstance(value, str) else value


def argv_of(svc: dict[str, Any]) -> list[str]:
    """What the container runs: an entrypoint override drops the image's CMD too (as `docker run --entrypoint`)."""
    final = final_stage(dockerfile_of(svc))
    image_entrypoint = [exec_form(i) for i in final if i.keyword == "ENTRYPOINT"]
    image_cmd = [exec_form(i) for i in final if i.keyword == "CMD"]
    entrypoint = as_list(svc.get("entrypoint"))
    command = as_list(svc.get("command"))
    if entrypoint is None:
        entrypoint = image_entrypoint[-1] if image_entrypoint else []
        if command is None:
            command = image_cmd[-1] if image_cmd else []
    return [*entrypoint, *(command or [])]


def mp_rbfn_steps(argv: list[str]) -> list[list[str]]:
    """An `mp-rbfn ...` argv, or a `sh -c "mp-rbfn ... && mp-rbfn ..."` chain, as the mp-rbfn argument lists."""
    if argv[:2] == ["sh", "-c"]:
        assert len(argv) == 3, argv
        steps = [shlex.split(part) for part in argv[2].split("&&")]
    else:
        steps = [argv]
    for words in steps:
        assert words and words[0] == "mp-rbfn", f"not an mp-rbfn command: {words}"
        assert not {";", "|", "||", "&", ">", "<"} & set(words), f"a shell operator in {words}"
    return [words[1:] for words in steps]


def parse_mp_rbfn(args: list[str]) -> Any:
    from mp_rbfn.cli import build_parser

    try:
        return build_parser().parse_args(args)
    except SystemExit as exc:  # argparse has printed the problem to stderr
        pytest.fail(f"`mp-rbfn {shlex.join(args)}` is refused by the CLI (exit {exc.code})")


def parse_dask(args: list[str]) -> dict[str, Any]:
    pytest.importorskip("distributed")
    import click

    commands = {ep.name: ep for ep in importlib.metadata.entry_points(group="dask_cli")}
    assert args and args[0] in {"scheduler", "worker"}, f"not `dask scheduler` / `dask worker`: {args}"
    command = commands[args[0]].load()
    try:
        return command.make_context(f"dask {args[0]}", list(args[1:])).params
    except click.ClickException as exc:
        pytest.fail(f"`dask {shlex.join(args)}` is refused: {exc.format_message()}")


def mounts(svc: dict[str, Any]) -> dict[str, tuple[str, bool]]:
    """Container path -> (source, read-only) of the service's short-syntax volumes."""
    found = {}
    for spec in svc.get("volumes", []):
        source, target, *mode = spec.split(":")
        found[target] = (source, "ro" in (mode[0].split(",") if mode else []))
    return found


def duration_s(value: str) -> float:
    parts = re.findall(r"(\d+(?:\.\d+)?)(h|ms|us|m|s)", value)
    assert parts and "".join(n + u for n, u in parts) == value, f"not a compose duration: {value!r}"
    return sum(float(n) * {"h": 3600, "m": 60, "s": 1, "ms": 1e-3, "us": 1e-6}[u] for n, u in parts)


def docker_requirements(*extras: str) -> list[str]:
    out = subprocess.run([sys.executable, str(DOCKER / "requirements.py"), "--pyproject", str(ROOT / "pyproject.toml"),
                          *extras], capture_output=True, text=True, check=True, timeout=60)  # fmt: skip
    return out.stdout.split()


def closure(requirements: list[str]) -> set[str]:
    """The installed distributions ``requirements`` pull in (markers and extras evaluated), canonical names."""
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    seen: set[tuple[str, frozenset[str]]] = set()
    todo = [Requirement(r) for r in requirements]
    while todo:
        req = todo.pop()
        key = (canonicalize_name(req.name), frozenset(req.extras))
        if key in seen:
            continue
        seen.add(key)
        try:
            dist = importlib.metadata.distribution(req.name)
        except importlib.metadata.PackageNotFoundError:
            continue
        for line in dist.requires or []:
            sub = Requirement(line)
            if sub.marker is None or any(sub.marker.evaluate({"extra": e}) for e in {"", *req.extras}):
                todo.append(sub)
    return {name for name, _ in seen}


def third_party_imports(files: list[Path], top_level_only: bool = False) -> set[str]:
    import ast

    names: set[str] = set()
    for path in files:
        tree = ast.parse(path.read_text())
        nodes = tree.body if top_level_only else list(ast.walk(tree))
        for node in nodes:
            if isinstance(node, ast.Import):
                names.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names - set(sys.stdlib_module_names) - FIRST_PARTY - {"__future__"}


def missing_distributions(modules: set[str], allowed: set[str]) -> dict[str, list[str]]:
    from packaging.utils import canonicalize_name

    providers = importlib.metadata.packages_distributions()
    missing: dict[str, list[str]] = {}
    for module in sorted(modules):
        dists = [str(canonicalize_name(d)) for d in providers.get(module, [])]
        if not set(dists) & allowed:
            missing[module] = dists or ["(not installed here)"]
    return missing


def is_source(path: Path) -> bool:
    """Not build output: no caches, no egg-info, none of the generated gRPC modules (grpc_gen/__init__.py is not)."""
    rel = path.relative_to(ROOT)
    if "__pycache__" in rel.parts or any(part.endswith(".egg-info") for part in rel.parts):
        return False
    return "grpc_gen" not in rel.parts or (
        rel.parent.as_posix() == "mp_rbfn/service/grpc_gen" and rel.name in HAND_WRITTEN_GEN
    )


HAND_WRITTEN_GEN = {"__init__.py", "__main__.py", "codegen.py"}  # the rest of grpc_gen/ is protoc output


def hand_written(directory: str) -> list[Path]:
    return [p for p in sorted((ROOT / directory).rglob("*.py")) if is_source(p)]


def dockerignore_excludes(path: str, patterns: list[str]) -> bool:
    """Docker's rule: the last matching pattern wins; a pattern matching a directory covers what is in it."""
    excluded = False
    for pattern in patterns:
        negate = pattern.startswith("!")
        body = pattern[1:] if negate else pattern
        regex = re.escape(body.strip("/")).replace(r"\*\*/", "(?:.*/)?").replace(r"\*\*", ".*")
        regex = regex.replace(r"\*", "[^/]*").replace(r"\?", "[^/]")
        regex = re.sub(r"\\\[(.*?)\\\]", lambda m: "[" + m.group(1).replace("\\", "") + "]", regex)
        parts = path.split("/")
        if any(re.fullmatch(regex, "/".join(parts[:n])) for n in range(1, len(parts) + 1)):
            excluded = not negate
    return excluded


def shipped_versions() -> list[str]:
    """The model versions the images ship: .dockerignore's `!models/<name>/<version>` lines."""
    lines = (ROOT / ".dockerignore").read_text().splitlines()
    return [m.group(1) for line in lines if (m := re.fullmatch(r"!models/([^/*]+/\d+)/?", line.strip()))]
