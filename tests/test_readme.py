"""The README starts with exactly two commands, and CI runs the second one."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    blocks = text.split("```bash\n")[1:]
    return [b.split("```", 1)[0].strip() for b in blocks]


def test_readme_has_two_commands_and_ci_runs_the_second():
    cmds = readme_commands()
    assert len(cmds) == 2 and all("\n" not in c for c in cmds)
    assert cmds[0].startswith("python3 -m venv .venv && ") and cmds[1].startswith("python3 -m venv .venv && ")
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert cmds[1] in ci


def test_the_main_job_deploys_the_shipped_pretrained_policy_and_writes_a_recording():
    first = readme_commands()[0]
    assert "tether deploy --robot panda --policy policies/pretrained/panda-reach" in first and "--log run.rrd" in first
    assert (ROOT / "policies" / "pretrained" / "panda-reach" / "manifest.json").is_file()
