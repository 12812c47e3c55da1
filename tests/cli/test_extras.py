"""Optional pieces stay optional: recording and the browser view are extras with clear
errors when missing, and the core install neither needs nor loads them."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from cbfswarm.cli import main
from tests.support.launching import one_line_error

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    ("argv", "module", "extra"),
    [
        (["record", "--out", "{tmp}/run.mcap", "--connect", "tcp/127.0.0.1:9"], "mcap", "record"),
        (["report", "{tmp}/run.mcap"], "mcap", "record"),
        (["launch", "--agents", "2", "--record", "{tmp}/run.mcap"], "mcap", "record"),
        (["view", "--port", "0"], "websockets", "view"),
        (["view", "{tmp}/run.mcap", "--port", "0"], "websockets", "view"),
    ],
    ids=["record", "report", "launch --record", "view", "view replay"],
)
def test_a_missing_extra_is_a_one_line_error_naming_it(
    argv: list[str],
    module: str,
    extra: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    for name in list(sys.modules):
        if name == module or name.startswith(f"{module}."):
            monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, module, None)  # import mcap -> ModuleNotFoundError
    args = [part.replace("{tmp}", str(tmp_path)) for part in argv]
    assert main([*args, "--out", str(tmp_path / "out")] if argv[0] == "launch" else args) == 2
    line = one_line_error(capsys.readouterr().err, argv[0])
    assert f"pip install 'cbfswarm[{extra}]'" in line, line
    assert not (tmp_path / "run.mcap").exists()


def test_the_core_install_does_not_grow() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = " ".join(project["dependencies"])
    for name in ("mcap", "websockets", "playwright", "jsonschema"):
        assert name not in core
    extras = project["optional-dependencies"]
    assert any(d.startswith("mcap") for d in extras["record"])
    assert any(d.startswith("websockets") for d in extras["view"])
    assert {"cbfswarm[record]", "cbfswarm[view]"} <= set(extras["dev"])


def test_parsing_the_new_commands_loads_no_extra() -> None:
    code = (
        "import sys\n"
        "from cbfswarm.cli import build_parser\n"
        "for command in ('record', 'report', 'view', 'launch'):\n"
        "    build_parser(only=command)\n"
        "loaded = sorted(m for m in sys.modules if m.split('.')[0] in "
        "('mcap', 'websockets', 'playwright', 'matplotlib'))\n"
        "print(loaded)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    assert done.stdout.strip() == "[]", done.stdout
