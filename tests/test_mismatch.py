"""`tether fuzz --mismatch`: campaigns on twins that differ from the layer's model, drawn per episode.

Whether the layer keeps its guarantee inside the envelope is tested with the layer (the campaign
matrix); these tests hold the harness itself: what it draws, that the twin really differs, that the
report says what was used, and that a bad spec moves nothing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tether.policies.tasks import DomainRandomization, TaskError
from tether.runtime.fuzz import Mismatch, run_campaign
from tether.runtime.mujoco_backend import MujocoTwin, Perturbations
from tether.tools.cli import main


def tether(*argv: str) -> int:
    return main(list(argv))


def test_a_spec_is_a_preset_then_ranges_per_key() -> None:
    r = DomainRandomization.parse("full,mass_scale=0.7:1.3,latency_ticks=2")
    assert r.mass_scale == (0.7, 1.3) and r.latency_ticks == (2, 2)
    assert r.payload_kg == DomainRandomization.preset("full").payload_kg  # the preset's, untouched
    assert DomainRandomization.parse("q_quantum=0.0004").q_quantum == (0.0004, 0.0004)
    for spec, message in (("mass_scale=1.2:0.8", "min 1.2 > max 0.8"), ("wobble=1", "unknown randomization key"),
                          ("mass_scale", "unknown randomization preset"), ("payload_kg=a:b", "expected numbers"),
                          ("payload_kg=1:2:3", "expected LO:HI"), ("latency_ticks=0.5", "integers"),
                          ("payload_kg=-1:0", "0 <= lo <= hi"), ("", "empty")):
        with pytest.raises(TaskError, match=message):
            DomainRandomization.parse(spec)


def test_draws_reach_both_ends_of_every_range() -> None:
    r = DomainRandomization.parse("mass_scale=0.75:1.25,latency_ticks=0:1")
    rng = np.random.default_rng(0)
    draws = [r.sample(rng, ends=0.5) for _ in range(200)]
    masses = np.array([p.mass_scale for p in draws])
    assert (masses == 0.75).sum() > 20 and (masses == 1.25).sum() > 20  # the corners, often
    assert ((masses > 0.75) & (masses < 1.25)).sum() > 50  # and the inside
    assert {p.latency_ticks for p in draws} == {0, 1}
    assert all(isinstance(p.latency_ticks, int) for p in draws)


def test_quantised_readings_are_multiples_of_the_step(panda) -> None:
    step_q, step_dq = 3.8e-4, 5e-3
    twin = MujocoTwin(panda, control_dt=0.002, perturbations=Perturbations(q_quantum=step_q, dq_quantum=step_dq),
                      dq0=np.linspace(-0.3, 0.3, panda.nv))
    twin.start()
    s = twin.read()
    np.testing.assert_allclose(s.q / step_q, np.round(s.q / step_q), atol=1e-9)
    np.testing.assert_allclose(s.dq / step_dq, np.round(s.dq / step_dq), atol=1e-9)
    assert np.abs(s.q - twin.twin.positions()).max() <= step_q / 2 + 1e-12
    assert np.abs(s.q - twin.twin.positions()).max() > 0  # panda's home is not on the grid


def test_each_episode_runs_on_a_new_twin_drawn_from_the_mismatch(panda) -> None:
    drawn: list[Perturbations] = []

    def draw(rng: np.random.Generator) -> Perturbations:
        drawn.append(Perturbations(mass_scale=float(rng.uniform(0.75, 1.25)), payload_kg=1.0))
        return drawn[-1]

    ranges = {"mass_scale": [0.75, 1.25], "payload_kg": [1.0, 1.0]}
    res = run_campaign(panda, "random", ticks=300, rate_hz=500.0, episode_ticks=100, mismatch=Mismatch(draw, ranges))
    assert len(drawn) == 3 and len({p.mass_scale for p in drawn}) == 3
    assert res.mismatch == ranges and res.as_dict()["mismatch"] == ranges
    by_attack = res.violations_by_attack["random"]
    assert by_attack == res.violations  # one attack: all of them
    nominal = run_campaign(panda, "random", ticks=300, rate_hz=500.0, episode_ticks=100)
    assert nominal.mismatch is None
    assert nominal.episodes == res.episodes and nominal.ticks == res.ticks
    # the same start states and attack commands (the draws use their own stream), another plant
    assert res.smallest_margins != nominal.smallest_margins


def test_fuzz_mismatch_reports_the_envelope_and_violations_per_attack(capsys) -> None:
    rc = tether("fuzz", "--robot", "double_pendulum", "--attack", "all", "--ticks", "700", "--rate", "250",
                "--mismatch", "default,payload_kg=0.1:0.3,latency_ticks=1", "--json")
    d = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc in (0, 1)
    assert d["mismatch"]["payload_kg"] == [0.1, 0.3] and d["mismatch"]["latency_ticks"] == [1, 1]
    assert d["mismatch"]["mass_scale"] == [0.75, 1.25]  # the default envelope's
    assert set(d["violations_by_attack"]) == {"random", "bang-bang", "limits", "collision", "nan", "plane",
                                              "tcp-whip", "sweep"}
    for kind, total in d["violations"].items():
        assert sum(c[kind] for c in d["violations_by_attack"].values()) == total
    assert (rc == 0) == (sum(d["violations"].values()) == 0)


@pytest.mark.parametrize("spec, message", [
    ("wobble=1", "--mismatch: unknown key 'wobble'"),
    ("mass_scale=1.3:0.7", "--mismatch: mass_scale=1.3:0.7: min 1.3 > max 0.7"),
    ("huge", "--mismatch: unknown preset 'huge'"),
    ("latency_ticks=0:20000", "latency_ticks must be <= 10000"),
])
def test_a_bad_mismatch_spec_is_refused_before_anything_runs(spec, message, capsys) -> None:
    assert tether("fuzz", "--robot", "double_pendulum", "--ticks", "10", "--mismatch", spec) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
