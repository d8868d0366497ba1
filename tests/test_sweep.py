"""`tether sweep`, `tether fuzz --ray` and `tether eval --matrix --ray` on a real local Ray instance (2 workers),
against serial runs.

The runs are short (600 steps of the double pendulum, 32-wide networks): they check that a run made as a
Ray task is the run `tether train` makes (weights bit for bit), that a bad run fails alone, that --resume
reruns nothing finished, and that fuzz campaigns give the same results on Ray as serially.
"""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest

from tether.tools.cli import main

SWEEP = """\
[sweep]
robot = "double_pendulum"
steps = 600
threads = 1
hidden = "32,32"
batch_size = 64
learning_starts = 200
eval_every = 300
eval_episodes = 2
episode_s = 1.0

[[runs]]
algo = ["td3", "sac"]
seed = [0, 1]

[[runs]]
name = "bad-rate"
algo = "td3"
rate = 300

[[runs]]
name = "no-robot"
robot = "nobot"
"""


def tether(*argv: str) -> int:
    return main(list(argv))


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "sweep.toml"
    path.write_text(textwrap.dedent(text))
    return path


def _one_line_error(capsys, command: str) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"tether {command}: error: "), err
    return err


@pytest.mark.timeout(600)
def test_a_sweep_on_ray_makes_the_runs_tether_train_makes_and_resume_reruns_nothing(tmp_path, capsys) -> None:
    sweep_file = _write(tmp_path, SWEEP)
    out = tmp_path / "sweep"
    assert tether("sweep", str(sweep_file), "--out", str(out), "--workers", "2", "--json") == 1  # 2 runs failed
    result = json.loads(capsys.readouterr().out)
    runs = {r["name"]: r for r in result["runs"]}
    good = [n for n, r in runs.items() if r["status"] == "ok"]
    assert len(good) == 4 and {"bad-rate", "no-robot"} <= set(runs)

    # the bad runs failed alone, each with its message and its log
    bad, nobot = runs["bad-rate"], runs["no-robot"]
    assert bad["status"] == "failed" and "does not divide the control period" in bad["error"]
    assert nobot["status"] == "failed" and "unknown robot 'nobot'" in nobot["error"]
    assert "unknown robot 'nobot'" in Path(nobot["log"]).read_text()
    assert nobot["node"]["node_id"], "the worker's failure came back from a Ray task"
    assert result["failed"] == 2

    # the manifest names Ray, the nodes' CPU models and the tether commit
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["ray"]["version"] == "2.60.0"
    assert all(n["address"] == "127.0.0.1" for n in manifest["ray"]["nodes"])
    assert manifest["ray"]["nodes"][0]["cpu_models"] and "commit" in manifest["tether"]
    assert {r["node"]["node_id"] for r in manifest["runs"] if r["name"] in good} <= {
        n["node_id"] for n in manifest["ray"]["nodes"]}
    configs = {json.dumps(c["configuration"], sort_keys=True): c for c in result["configurations"]}
    assert sum(c["finished"] for c in configs.values()) == 4 and len(configs) == 4  # td3, sac, bad-rate, no-robot
    assert result["best"]["name"] in good and Path(result["best"]["artifact"]).is_dir()

    # each run is the run `tether train` makes with the same options, here, serially: the same weights
    planned = {p["name"]: p["command"] for p in manifest["planned"]}
    for name in good:
        argv = planned[name][2:]
        serial = tmp_path / "serial" / name
        argv[argv.index("--out") + 1] = str(serial)
        assert tether("train", *argv, "--json") == 0
        capsys.readouterr()
        assert (serial / "policy.safetensors").read_bytes() == (out / name / "policy.safetensors").read_bytes(), name
        assert (serial / "progress.csv").read_text().count("\n") == (out / name / "progress.csv").read_text().count(
            "\n")

    # --resume skips every complete run (nothing rewritten) and makes the failed ones again (--retries: twice)
    stamps = {n: (out / n / "policy.safetensors").stat().st_mtime_ns for n in good}
    assert tether("sweep", str(sweep_file), "--out", str(out), "--resume", "--serial", "--retries", "1",
                  "--json") == 1
    again = {r["name"]: r for r in json.loads(capsys.readouterr().out)["runs"]}
    assert all(again[n]["skipped"] and again[n]["status"] == "ok" for n in good)
    assert {n: (out / n / "policy.safetensors").stat().st_mtime_ns for n in good} == stamps
    assert again["no-robot"]["status"] == "failed" and again["no-robot"]["attempts"] == 2

    # a changed setting is not "complete": that run would be made again
    from tether.tools.sweep import finished, load_sweep

    specs = {s.name: s for s in load_sweep(sweep_file)}
    assert finished(out / good[0], specs[good[0]]) is not None
    (tmp_path / "changed.toml").write_text(SWEEP.replace("steps = 600", "steps = 900"))
    changed = {s.name: s for s in load_sweep(tmp_path / "changed.toml")}
    assert finished(out / good[0], changed[good[0]]) is None


@pytest.mark.timeout(300)
def test_a_fuzz_campaign_over_three_robots_on_ray_reports_what_the_serial_one_does(capsys) -> None:
    argv = ["fuzz", "--robot", "double_pendulum,so101,z1", "--attack", "all", "--ticks", "150", "--rate", "250",
            "--json"]
    serial_rc = tether(*argv)
    serial = json.loads(capsys.readouterr().out)["campaigns"]
    ray_rc = tether(*argv, "--ray", "--workers", "2")
    on_ray = json.loads(capsys.readouterr().out)["campaigns"]
    assert serial_rc == ray_rc
    assert [c["robot"] for c in on_ray] == ["double_pendulum", "so101", "z1"]
    for a, b in zip(serial, on_ray, strict=True):
        for key in ("violations", "first_violations", "smallest_margins", "stops", "stops_by_cause", "interventions",
                    "episodes", "ticks"):
            assert a[key] == b[key], (a["robot"], key)
    assert any(c["interventions"] > 0 for c in serial)  # the attacks made the layer act


@pytest.mark.timeout(300)
def test_an_eval_matrix_on_ray_gives_the_serial_matrix_cell_for_cell(capsys) -> None:
    """Each cell a Ray task that loads the shipped artifact itself; the CAN cell's buses live in its worker."""
    policy = Path(__file__).resolve().parents[1] / "policies" / "pretrained" / "panda-reach"
    argv = ["eval", "--policy", str(policy), "--shielded", "--matrix", "nominal;payload_kg=3;latency_ticks=2;can",
            "--episodes", "2", "--json"]
    assert tether(*argv) == 0
    serial = json.loads(capsys.readouterr().out)
    assert tether(*argv, "--ray", "--workers", "2") == 0
    on_ray = json.loads(capsys.readouterr().out)
    assert [c["name"] for c in on_ray["cells"]] == ["nominal", "payload_kg=3", "latency_ticks=2", "can (HIL lock-step)"]
    assert on_ray == serial  # every figure of every cell, and the worst cell named from them
    assert len({c["mean_final_distance_m"] for c in serial["cells"]}) == 4  # four different twins, not one four times


def _loopback(ip: str) -> bool:
    import ipaddress

    addr = ipaddress.ip_address(ip)
    return bool((getattr(addr, "ipv4_mapped", None) or addr).is_loopback)  # ::ffff:127.0.0.1 is 127.0.0.1


@pytest.fixture(scope="class")
def local_ray():
    """One local Ray instance (2 CPUs) for the tests of a class; the CLI tests start their own."""
    from tether.tools.cluster import ray_session

    with ray_session(None, 2) as ray:
        yield ray


class TestOnOneLocalRayInstance:
    def test_it_listens_on_127_0_0_1_only_and_runs_tasks_at_this_process_priority(self, local_ray) -> None:
        import os

        import psutil

        assert local_ray.get(local_ray.remote(lambda: os.nice(0)).remote()) == os.nice(0)  # not Ray's nice 15

        assert [n["NodeManagerAddress"] for n in local_ray.nodes()] == ["127.0.0.1"]
        me = psutil.Process()
        pids = {me.pid} | {p.pid for p in me.children(recursive=True)}
        listening = [c.laddr for c in psutil.net_connections(kind="inet")
                     if c.status == psutil.CONN_LISTEN and c.pid in pids]
        assert listening and all(_loopback(addr.ip) for addr in listening), listening

    @pytest.mark.timeout(300)
    def test_an_interrupt_cancels_the_runs_in_flight_and_keeps_the_finished_ones(self, local_ray, tmp_path) -> None:
        from tether.policies.artifact import load_artifact
        from tether.tools.sweep import load_sweep, run_sweep

        # a short run and a long one at once; the interrupt comes when the short one has finished
        path = _write(tmp_path, SWEEP.split("[[runs]]")[0] + "[[runs]]\nname = 'short'\nsteps = 300\n"
                      "[[runs]]\nname = 'long'\nsteps = 100000\n")
        specs = load_sweep(path)
        seen: list[dict] = []

        def interrupt(result: dict) -> None:
            seen.append(result)
            raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            run_sweep(specs, tmp_path / "out", ray=local_ray, workers=2, on_result=interrupt)
        assert [r["name"] for r in seen] == ["short"] and seen[0]["status"] == "ok"
        assert load_artifact(tmp_path / "out" / "short").algorithm == "sac"  # intact, its hash checked
        # the long run was cancelled: the instance has its CPUs back and runs the next task at once
        assert local_ray.get(local_ray.remote(num_cpus=2)(lambda: 1).remote(), timeout=120) == 1
        assert not (tmp_path / "out" / "long" / "manifest.json").exists()


@pytest.mark.parametrize(("text", "extra", "message"), [
    ("[sweep]\nrobot = 'panda'\nsteps = 100\nlearning_rate = 0.1\n", [], "unknown key 'learning_rate'"),
    ("[sweep]\nrobot = 'panda'\nsteps = 100\nout = 'x'\n", [], "unknown key 'out' (the sweep sets it per run)"),
    ("[sweep]\nrobot = 'panda'\n", [], "steps is not set"),
    ("[sweep]\nrobot = 'panda'\nsteps = 100\nshielded = 'yes'\n", [], "shielded is a switch"),
    ("[sweep]\nrobot = 'panda'\nsteps = 100\nseed = []\n", [], "seed is an empty list"),
    ("[sweep]\nrobot = 'panda'\nsteps = 100\nseed = [1, 1]\n", [], "are the same configuration"),
    ("[sweep\n", [], "not valid TOML"),
    ("[grid]\nrobot = 'panda'\n", [], "unknown top-level key 'grid'"),
    ("[sweep]\nrobot = 'panda'\nsteps = 100\n", ["--serial", "--address", "auto"], "--serial runs in this process"),
    ("[sweep]\nrobot = 'panda'\nsteps = 100\n", ["--workers", "0"], "--workers must be > 0"),
    ("[sweep]\nrobot = 'panda'\nsteps = 100\n", ["--address", "nohost"], "--address 'nohost'"),
])
def test_a_bad_sweep_file_or_option_exits_2_before_anything_runs(text, extra, message, tmp_path, capsys) -> None:
    path = tmp_path / "s.toml"
    path.write_text(text)
    out = tmp_path / "out"
    assert tether("sweep", str(path), "--out", str(out), *extra) == 2
    assert message in _one_line_error(capsys, "sweep")
    assert not out.exists()


def test_a_sweep_refuses_an_out_dir_in_use_and_names_the_runs_from_their_axes(tmp_path, capsys) -> None:
    from tether.tools.sweep import load_sweep

    path = _write(tmp_path, SWEEP)
    names = [s.name for s in load_sweep(path)]
    assert names[:4] == ["double_pendulum_td3_seed-0", "double_pendulum_td3_seed-1", "double_pendulum_sac_seed-0",
                         "double_pendulum_sac_seed-1"] and names[4:] == ["bad-rate", "no-robot"]
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "f").write_text("x")
    assert tether("sweep", str(path), "--out", str(tmp_path / "used"), "--serial") == 2
    assert "is not empty" in _one_line_error(capsys, "sweep")


@pytest.mark.parametrize(("argv", "message"), [
    (["--robot", "double_pendulum,nobot"], "unknown robot 'nobot'"),
    (["--robot", "double_pendulum", "--rate", "250,2000"], "--rate 2000 Hz is outside 250-1000 Hz"),
    (["--robot", "double_pendulum", "--seed", "0,1.5"], "--seed '0,1.5': expected an integer"),
    (["--robot", "double_pendulum", "--address", "auto"], "--address and --workers go with --ray"),
    (["--robot", "double_pendulum", "--ray", "--address", "nohost"], "--address 'nohost'"),
])
def test_fuzz_lists_and_ray_options_refuse_bad_input_with_exit_2(argv, message, capsys) -> None:
    assert tether("fuzz", *argv, "--ticks", "10") == 2
    assert message in _one_line_error(capsys, "fuzz")


def test_without_ray_the_sweep_says_how_to_install_it_and_serial_needs_no_ray(tmp_path) -> None:
    import subprocess
    import sys

    path = tmp_path / "s.toml"
    path.write_text("[sweep]\nrobot = 'double_pendulum'\nsteps = 50\neval_every = 0\nhidden = '16,16'\nthreads = 1\n")
    code = ("import sys; sys.modules['ray'] = None\n"  # this interpreter cannot import ray
            "from tether.tools.cli import main; sys.exit(main(sys.argv[1:]))")
    proc = subprocess.run([sys.executable, "-c", code, "sweep", str(path), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "pip install 'ray==2.60.0'" in proc.stderr and "--serial" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not (tmp_path / "out").exists()
    proc = subprocess.run([sys.executable, "-c", code, "sweep", str(path), "--out", str(tmp_path / "out"), "--serial",
                           "--json"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "out" / "run" / "policy.safetensors").is_file()


@pytest.mark.timeout(300)
def test_bench_sweep_json(capsys) -> None:
    """`tether bench sweep` (tiny: 2 runs of 50 steps, 1 worker): its figures are there and the ways agree."""
    assert tether("bench", "sweep", "--runs", "2", "--steps", "50", "--workers", "1", "--json") == 0
    r = json.loads(capsys.readouterr().out)
    assert r["identical_weights"] is True and r["runs"] == 2 and set(r["ray"]) == {"1"}
    assert r["ray"]["1"]["speedup_vs_1_worker"] == 1.0 and r["ray"]["1"]["overhead_per_run_s"]["max"] >= 0
    assert r["serial"]["wall_s"] > 0 and "overhead_vs_serial_per_run_s" in r and r["machine"]["cpus"] >= 1
