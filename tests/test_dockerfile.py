"""The Dockerfile and the systemd unit, read as their tools would (no Docker engine or systemd
runs here): what they copy exists and is not ignored, they run the real console script as a
non-root user, and their command lines parse with the real CLI."""

from __future__ import annotations

import fnmatch
import json
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from airbrake_diag.cli.main import build_parser

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ Dockerfile
def dockerfile_instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) in order: comments dropped, ``\\`` continuations joined."""
    out: list[tuple[str, str]] = []
    pending = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if pending and line.startswith("#"):  # a comment inside a continued instruction
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        full = (pending + line).strip()
        pending = ""
        if full:
            word, _, args = full.partition(" ")
            out.append((word.upper(), args.strip()))
    assert not pending, "the Dockerfile ends inside a continued line"
    return out


def exec_form(args: str) -> list[str]:
    """A JSON-array (exec form) argument, as Docker requires for signals to reach the app."""
    value = json.loads(args)
    assert isinstance(value, list) and all(isinstance(v, str) for v in value), args
    return value


@pytest.fixture(scope="module")
def dockerfile():
    return dockerfile_instructions((ROOT / "Dockerfile").read_text())


@pytest.fixture(scope="module")
def console_script():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {"airbrake-diag": "airbrake_diag.cli.main:main"}
    return "airbrake-diag"


def dockerignored(path: str, patterns: list[str]) -> bool:
    """True if ``path`` (relative, '/'-separated) is excluded by .dockerignore ``patterns``
    (the last matching pattern wins; '!' re-includes; a match on a parent excludes)."""
    parts = path.split("/")
    candidates = ["/".join(parts[:i]) for i in range(1, len(parts) + 1)]
    ignored = False
    for pattern in patterns:
        negate = pattern.startswith("!")
        pat = pattern[1:] if negate else pattern
        pat = pat.strip("/")
        for cand in candidates:
            if fnmatch.fnmatch(cand, pat) or (pat.startswith("**/")
                                             and fnmatch.fnmatch(cand.split("/")[-1], pat[3:])):
                ignored = not negate
                break
    return ignored


def test_the_image_is_python_311_slim_and_installs_the_package(dockerfile):
    froms = [args for word, args in dockerfile if word == "FROM"]
    assert froms == ["python:3.11-slim"]
    runs = " && ".join(args for word, args in dockerfile if word == "RUN")
    assert re.search(r"\bpip install \.(\s|$)", runs), "installs the package itself"


def test_what_the_build_copies_exists_and_is_not_dockerignored(dockerfile):
    patterns = [line.strip() for line in (ROOT / ".dockerignore").read_text().splitlines()
                if line.strip() and not line.startswith("#")]
    sources = []
    for word, args in dockerfile:
        if word in ("COPY", "ADD"):
            assert word == "COPY", "COPY, not ADD (no remote fetches)"
            *src, _dest = args.split()
            sources += [s for s in src if not s.startswith("--")]
    assert set(sources) >= {"pyproject.toml", "README.md", "airbrake_diag", "configs"}
    for src in sources:
        assert (ROOT / src).exists(), f"COPY {src}: no such file in the repository"
        assert not dockerignored(src, patterns), f"COPY {src}: excluded by .dockerignore"
    # what the build must not carry
    for path in (".venv", ".git", "tests", "airbrake_diag/__pycache__/x.pyc",
                 "airbrake_diag/model/__pycache__/kernel.nbi", "run.mcap"):
        assert dockerignored(path, patterns), f"{path} would go into the build context"


def test_the_daemon_runs_as_a_non_root_user(dockerfile):
    words = [w for w, _ in dockerfile]
    users = [args for w, args in dockerfile if w == "USER"]
    assert users, "no USER: the container would run as root"
    user = users[-1].split(":")[0]
    assert user not in ("root", "0")
    assert words.index("USER") > max(i for i, w in enumerate(words) if w == "RUN"), \
        "USER comes after the last RUN, so nothing later runs as root"
    assert "--uid 10001" in " ".join(args for w, args in dockerfile if w == "RUN")
    assert user == "10001"


def test_numba_caches_into_a_directory_the_user_owns(dockerfile):
    env = " ".join(args for w, args in dockerfile if w == "ENV")
    m = re.search(r"NUMBA_CACHE_DIR=(\S+)", env)
    assert m, "NUMBA_CACHE_DIR is not set"
    cache = m.group(1)
    runs = " ".join(args for w, args in dockerfile if w == "RUN")
    chowned = re.findall(r"chown -R \S+ ([^&]+)", runs)
    assert any(cache.startswith(d) for part in chowned for d in part.split()), \
        f"{cache} is not chowned to the runtime user"


def test_entrypoint_is_the_console_script_and_the_default_command_parses(
        dockerfile, console_script):
    (entrypoint,) = [exec_form(a) for w, a in dockerfile if w == "ENTRYPOINT"]
    (cmd,) = [exec_form(a) for w, a in dockerfile if w == "CMD"]
    assert entrypoint == [console_script]
    assert cmd[0] == "run"
    args = build_parser().parse_args(entrypoint[1:] + cmd)
    assert args.command == "run"
    # the config the default command names is one the image copies from configs/
    assert Path(args.config).parent == Path("/etc/airbrake-diag")
    assert (ROOT / "configs" / Path(args.config).name).is_file()
    stop = [a for w, a in dockerfile if w == "STOPSIGNAL"]
    assert stop in ([], ["SIGTERM"])


def test_the_installed_console_script_lists_the_run_subcommand(console_script):
    script = Path(sys.executable).with_name(console_script)
    out = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=60,
                         check=True).stdout
    assert re.search(r"^\s+run\s+the live daemon", out, re.MULTILINE), out


def test_the_dockerfile_documents_host_networking_for_socketcan():
    text = (ROOT / "Dockerfile").read_text()
    assert "docker run" in text and "--network host" in text


# ------------------------------------------------------------------ systemd unit
def unit_file(path: Path) -> dict[str, list[tuple[str, str]]]:
    """Sections of a systemd unit as (key, value) lists (keys may repeat)."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), [])
            continue
        key, _, value = line.partition("=")
        assert current is not None, f"{line!r} outside a section"
        current.append((key.strip(), value.strip()))
    return sections


@pytest.fixture(scope="module")
def service():
    return unit_file(ROOT / "deploy" / "airbrake-diag.service")


def one(section: list[tuple[str, str]], key: str) -> str:
    values = [v for k, v in section if k == key]
    assert len(values) == 1, f"{key}: {values}"
    return values[0]


def test_the_service_is_type_notify_with_watchdog_restart_and_its_own_user(service):
    s = service["Service"]
    assert one(s, "Type") == "notify"
    assert one(s, "Restart") == "on-failure"
    watchdog_s = float(one(s, "WatchdogSec"))
    # longer than a few reconnect attempts at the configured maximum backoff (5 s)
    assert watchdog_s >= 4 * 5.0
    assert one(s, "User") not in ("root", "0") and one(s, "User") == "airbrake-diag"
    assert "AF_CAN" in one(s, "RestrictAddressFamilies").split()
    assert "AF_UNIX" in one(s, "RestrictAddressFamilies").split()  # the notify socket
    assert "PrivateNetwork" not in dict(s), "the daemon needs the host's CAN interfaces"
    env = dict(v.split("=", 1) for k, v in s if k == "Environment")
    assert env["NUMBA_CACHE_DIR"].startswith("/var/cache/" + one(s, "CacheDirectory"))
    assert service["Install"] == [("WantedBy", "multi-user.target")]


def test_the_service_runs_the_console_script_with_a_command_line_that_parses(service,
                                                                            console_script):
    argv = shlex.split(one(service["Service"], "ExecStart"))
    assert Path(argv[0]).name == console_script and Path(argv[0]).is_absolute()
    args = build_parser().parse_args(argv[1:])
    assert (args.command, args.interface, args.channel) == ("run", "socketcan", "can0")
    assert "{time}" in args.log, "one log per start: a restart never overwrites"
    assert Path(args.log).parent == Path("/var/lib") / one(service["Service"], "StateDirectory")
    assert (ROOT / "configs" / Path(args.config).name).is_file()
