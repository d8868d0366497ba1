"""The README starts with exactly two commands, and CI runs the second one; every example of its user
guide is executed here, in order, so that the guide cannot rot."""

from __future__ import annotations

import contextlib
import os
import re
import shlex
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
BIN = Path(sys.executable).parent  # the environment's `tether` and `python`


def main(argv: list[str]) -> int:
    from tether.tools.cli import main as tether_main

    return tether_main(argv)


def readme_commands() -> list[str]:
    blocks = README.split("```bash\n")[1:]
    return [b.split("```", 1)[0].strip() for b in blocks]


def guide_blocks() -> list[tuple[str, str]]:
    """(language, text) of every fenced block of the user guide, in document order."""
    guide = README.split("## User guide", 1)[1]
    return [(m.group(1), m.group(2)) for m in re.finditer(r"```(\w+)\n(.*?)```", guide, flags=re.S)]


def test_readme_has_two_commands_and_ci_runs_the_second():
    cmds = readme_commands()
    assert len(cmds) == 2 and all("\n" not in c for c in cmds)
    assert cmds[0].startswith("python3 -m venv .venv && ") and cmds[1].startswith("python3 -m venv .venv && ")
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert cmds[1] in ci
    assert README.index("```bash") < README.index("## User guide")  # the guide comes below the two commands


def test_the_main_job_deploys_the_shipped_pretrained_policy_and_writes_a_recording():
    first = readme_commands()[0]
    assert "tether deploy --robot panda --policy policies/pretrained/panda-reach" in first and "--log run.rrd" in first
    assert (ROOT / "policies" / "pretrained" / "panda-reach" / "manifest.json").is_file()


def test_the_guide_covers_what_users_look_for():
    langs = [lang for lang, _ in guide_blocks()]
    assert langs.count("sh") >= 8 and "python" in langs and langs.count("toml") >= 2 and "text" in langs
    guide = README.split("## User guide", 1)[1]
    for topic in ("### Train, evaluate, deploy", "### Inspect in Rerun", "### Safety configuration",
                  "### Your own robot", "### Hardware in the loop", "### Motor maps",
                  "### Gymnasium and Stable-Baselines3", "| robot | DOF | loads | twin check |"):
        assert topic in guide


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    from tether.robots.catalog import erd_paths

    d = tmp_path_factory.mktemp("guide")
    (d / "policies").symlink_to(ROOT / "policies")
    (d / "arm.urdf").symlink_to(erd_paths("ur5")[0])
    return d


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    env["RERUN_ANALYTICS"] = "0"
    return env


def run_tether_line(line: str) -> int:
    """One `tether ...` line of the guide through the CLI's entry point (``> FILE`` redirects stdout)."""
    tokens = shlex.split(line)
    assert tokens[0] == "tether", f"a guide command starts with tether: {line!r}"
    argv, out = tokens[1:], None
    if ">" in argv:
        i = argv.index(">")
        argv, out = argv[:i], argv[i + 1]
    if out is None:
        return main(argv)
    with open(out, "w") as f, contextlib.redirect_stdout(f):
        return main(argv)


@pytest.mark.timeout(900)
def test_every_guide_example_runs(workdir, monkeypatch):
    """sh blocks: each line through tether's entry point, exit 0; python blocks: run; toml blocks:
    written to their file (the commands run in-process: a process each would spend most of the
    test importing torch and pinocchio again)."""
    monkeypatch.chdir(workdir)
    ran = 0
    for lang, text in guide_blocks():
        if lang == "toml":
            name = text.splitlines()[0].lstrip("#").strip()
            assert re.fullmatch(r"[\w.-]+\.toml", name), f"a toml block starts with '# FILE.toml', not {name!r}"
            (workdir / name).write_text(text)
        elif lang == "python":
            proc = subprocess.run([sys.executable, "-c", text], cwd=workdir, env=_env(), capture_output=True,
                                  text=True, timeout=600)
            assert proc.returncode == 0, f"python example failed:\n{proc.stderr[-3000:]}"
            ran += 1
        elif lang == "sh":
            for line in text.strip().splitlines():
                assert run_tether_line(line) == 0, f"`{line}` failed"
                ran += 1
    assert ran >= 15
    # what the examples say they leave behind
    assert (workdir / "runs" / "reach" / "manifest.json").is_file() and any((workdir / "runs" / "tb").iterdir())
    assert list((workdir / "runs" / "video").glob("*.mp4")) and (workdir / "runs" / "reach-sb3.onnx").is_file()
    assert "MISSING" in (workdir / "arm.toml").read_text() and (workdir / "runs" / "hil.rrd").is_file()


def _socketcan_available() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError):
        return False
    return True


def test_hardware_examples_parse_and_refuse_in_one_line_without_hardware(tmp_path):
    if _socketcan_available():
        pytest.skip("this machine has SocketCAN: the hardware examples would open real buses")
    from tether.tools.cli import build_parser

    lines = [ln for lang, text in guide_blocks() if lang == "text" for ln in text.strip().splitlines()]
    assert lines and all(ln.startswith("tether ") for ln in lines)
    for line in lines:
        argv = shlex.split(line)[1:]
        build_parser().parse_args(argv)  # every flag exists (argparse exits 2 otherwise)
        # (a deploy's pre-flight comes before the bus: a loaded machine would refuse its rate first)
        proc = subprocess.run([str(BIN / "tether"), *argv, "--duration", "1"] if "can-sim" in line else
                              [str(BIN / "tether"), *argv, "--duration", "1", "--no-log", "--no-preflight"],
                              cwd=tmp_path,
                              env=_env(), capture_output=True, text=True, timeout=300)
        err = [ln for ln in proc.stderr.strip().splitlines() if not ln.startswith("compil")]
        assert proc.returncode == 2 and len(err) == 1 and "cannot open bus" in err[0], proc.stderr


def test_safety_defaults_print_every_key_with_a_comment_and_load_back(tmp_path, capsys):
    import dataclasses

    from tether.safety import SafetyConfig

    capsys.readouterr()
    assert main(["safety", "defaults"]) == 0
    text = capsys.readouterr().out
    path = tmp_path / "safety.toml"
    path.write_text(text)
    assert SafetyConfig.from_toml(path) == SafetyConfig()
    lines = text.splitlines()
    for f in dataclasses.fields(SafetyConfig):
        at = next(i for i, ln in enumerate(lines) if re.match(rf"(# )?(\[safety\.)?{f.name}\b", ln))
        assert lines[at - 1].startswith("# ") and len(lines[at - 1]) > 4, f"{f.name} has no comment"
