"""Policies out and in: an artifact exported to ONNX, a Stable-Baselines3 model imported as an artifact.

ONNX (optional dependency ``tether[onnx]``): :func:`export_onnx` writes the artifact's deterministic
actor, normaliser included (``obs`` (batch, obs_dim) float32 -> ``action`` (batch, act_dim) in
[-1, 1]), with the manifest's robot, joints, rate and observation layout as ONNX metadata, then runs
the file in onnxruntime on random observations and refuses it unless it matches tether's numpy
policy to :data:`ONNX_TOLERANCE`.

SB3: :func:`import_sb3` reads a model zip's ``policy.pth`` (the policy's state dict) with
``torch.load(weights_only=True)``, and nothing else from the zip: its ``data`` entry holds
cloudpickled objects and is never read. Its tanh-squashed deterministic actor (SAC's ``latent_pi`` +
``mu``; TD3's and DDPG's ``mu``) becomes a tether artifact for a task this tether builds (robot, task,
action mode, rate), the observation unnormalised (SB3 keeps ``VecNormalize`` statistics outside the
zip). The actor must use SB3's default ReLU activation; the zip records another one only in its
pickled part, so :func:`import_sb3` cannot see it: a policy trained with another ``activation_fn``
imports but acts differently.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import re
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from .artifact import ArtifactError, PolicyArtifact, load_artifact, save_artifact

#: max |onnxruntime - tether's numpy policy| accepted by the export check
ONNX_TOLERANCE = 1e-5
#: the one entry of an SB3 zip that is read (a torch state dict; the policy's weights)
SB3_POLICY_ENTRY = "policy.pth"
SB3_MAX_ENTRY_BYTES = 1 << 30


class InteropError(ArtifactError):
    """An export or import refused (missing optional dependency, unreadable zip, unknown architecture)."""

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        super().__init__("interop", message, path)


# ------------------------------------------------------------------------------------------ ONNX
def _torch_actor(art: PolicyArtifact) -> Any:
    """The artifact's actor as a torch module computing exactly what :class:`NumpyMLPPolicy` computes."""
    import torch

    pol = art.policy
    weights = [torch.from_numpy(np.ascontiguousarray(wt.T)) for wt in pol._wt]
    biases = [torch.from_numpy(b) for b in pol._b]
    mean = torch.from_numpy(pol._mean) if pol._normalize else None
    inv_std = torch.from_numpy(pol._inv_std) if pol._normalize else None
    clip = pol._clip

    class Actor(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.layers = torch.nn.ModuleList()
            for w, b in zip(weights, biases, strict=True):
                lin = torch.nn.Linear(w.shape[1], w.shape[0])
                with torch.no_grad():
                    lin.weight.copy_(w)
                    lin.bias.copy_(b)
                self.layers.append(lin)
            if mean is not None:
                self.register_buffer("mean", mean.clone())
                self.register_buffer("inv_std", inv_std.clone())
            self.normalize = mean is not None

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            x = obs
            if self.normalize:
                x = (x - self.mean) * self.inv_std
                if clip is not None:
                    x = torch.clamp(x, -clip, clip)
            for i, lin in enumerate(self.layers):
                x = lin(x)
                if i < len(self.layers) - 1:
                    x = torch.relu(x)
            return torch.tanh(x)

    return Actor().eval()


def export_onnx(artifact_dir: str | Path, out: str | Path, samples: int = 256, seed: int = 0) -> dict[str, Any]:
    """Write ``out`` (.onnx) from the artifact and check it in onnxruntime; returns the check's figures."""
    try:
        import onnx
        import onnxruntime
    except ImportError:
        raise InteropError("ONNX export needs the optional dependency: pip install 'tether[onnx]'") from None
    import torch

    art = load_artifact(artifact_dir)
    out = Path(out)
    if out.suffix != ".onnx":
        raise InteropError(f"{out.name}: the output must end in .onnx", out)
    out.parent.mkdir(parents=True, exist_ok=True)
    actor = _torch_actor(art)
    dummy = torch.zeros(1, art.obs_dim, dtype=torch.float32)
    batch = torch.export.Dim("batch", min=1)
    tmp = out.with_name(f".{out.name}.tmp")
    exporter_log = logging.getLogger("torch.onnx")
    level = exporter_log.level
    exporter_log.setLevel(logging.ERROR)  # the exporter logs every torchvision op it skips
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            torch.onnx.export(actor, (dummy,), str(tmp), input_names=["obs"], output_names=["action"],
                              dynamic_shapes={"obs": {0: batch}}, dynamo=True, external_data=False, verbose=False)
    finally:
        exporter_log.setLevel(level)
    model = onnx.load(str(tmp))
    meta = {"tether.format": "tether.policy.onnx", "tether.robot": art.robot_name,
            "tether.joint_names": json.dumps(art.joint_names), "tether.rate_hz": repr(art.rate_hz),
            "tether.action_mode": art.action_mode, "tether.algorithm": art.algorithm,
            "tether.observation_layout": json.dumps([s.to_dict() for s in art.obs_layout]),
            "tether.weights_sha256": str(art.manifest["weights"]["sha256"])}
    for k, v in meta.items():
        model.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(model)
    onnx.save(model, str(tmp))
    # the check: observations around the normaliser's statistics (what the policy sees when deployed)
    rng = np.random.default_rng(seed)
    pol = art.policy
    scale = 1.0 / pol._inv_std if pol._normalize else np.ones(art.obs_dim, np.float32)
    center = pol._mean if pol._normalize else np.zeros(art.obs_dim, np.float32)
    obs = (center + 2.0 * scale * rng.standard_normal((samples, art.obs_dim))).astype(np.float32)
    session = onnxruntime.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
    got = session.run(["action"], {"obs": obs})[0]
    want = art.act(obs)
    err = float(np.abs(got - want).max())
    single = session.run(["action"], {"obs": obs[:1]})[0]
    err = max(err, float(np.abs(single - want[:1]).max()))
    if not err <= ONNX_TOLERANCE:
        tmp.unlink(missing_ok=True)
        raise InteropError(f"the exported model differs from the artifact by {err:.3g} > {ONNX_TOLERANCE:g} "
                           "in onnxruntime; not written", out)
    tmp.replace(out)
    return {"onnx": str(out), "artifact": str(artifact_dir), "obs_dim": art.obs_dim, "act_dim": art.act_dim,
            "samples": samples, "max_abs_error": err, "tolerance": ONNX_TOLERANCE,
            "onnxruntime": onnxruntime.__version__, "opset": int(model.opset_import[0].version)}


# ------------------------------------------------------------------------------------------ SB3
def read_sb3_state_dict(zip_path: str | Path) -> dict[str, np.ndarray]:
    """The policy state dict of an SB3 model zip: only ``policy.pth``, through ``torch.load(weights_only=True)``."""
    import torch

    path = Path(zip_path)
    if not path.is_file():
        raise InteropError("no such file", path)
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
            if SB3_POLICY_ENTRY not in names:
                raise InteropError(f"not a Stable-Baselines3 model zip: no {SB3_POLICY_ENTRY} "
                                   f"(entries: {', '.join(names[:8])})", path)
            info = zf.getinfo(SB3_POLICY_ENTRY)
            if info.file_size > SB3_MAX_ENTRY_BYTES:
                raise InteropError(f"{SB3_POLICY_ENTRY} is {info.file_size} bytes; refusing more than "
                                   f"{SB3_MAX_ENTRY_BYTES}", path)
            raw = zf.read(SB3_POLICY_ENTRY)
    except zipfile.BadZipFile as exc:
        raise InteropError(f"not a zip file ({exc})", path) from None
    try:
        state = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except Exception as exc:  # weights_only refuses anything but tensors and plain containers
        raise InteropError(f"{SB3_POLICY_ENTRY} is not a plain tensor state dict ({type(exc).__name__}: "
                           f"{' '.join(str(exc).split())[:200]})", path) from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise InteropError(f"{SB3_POLICY_ENTRY} is not a state dict of tensors", path)
    return {str(k): v.detach().cpu().numpy() for k, v in state.items()}


def _linear_chain(state: dict[str, np.ndarray], prefix: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """``prefix.{i}.weight/bias`` for increasing i (nn.Sequential with activations between)."""
    idx = sorted({int(m.group(1)) for k in state if (m := re.fullmatch(re.escape(prefix) + r"\.(\d+)\.weight", k))})
    return [(state[f"{prefix}.{i}.weight"], state[f"{prefix}.{i}.bias"]) for i in idx]


def sb3_actor_layers(state: dict[str, np.ndarray], path: Path | None = None) -> tuple[str, list[tuple[np.ndarray,
                                                                                                      np.ndarray]]]:
    """(algorithm, actor layers) of an SB3 SAC / TD3 / DDPG policy state dict (ReLU between, tanh after)."""
    if "actor.mu.weight" in state:  # SAC: latent_pi (Linear, ReLU)*, then mu; the action is tanh(mu)
        layers = _linear_chain(state, "actor.latent_pi")
        layers.append((state["actor.mu.weight"], state["actor.mu.bias"]))
        return "sac", layers
    layers = _linear_chain(state, "actor.mu")
    if layers:  # TD3 and DDPG: mu = (Linear, ReLU)*, Linear, Tanh; TD3 has twin critics
        return ("td3" if any(k.startswith("critic.qf1.") for k in state) else "ddpg"), layers
    if any(k.startswith("action_net.") for k in state):
        raise InteropError("this is an on-policy (PPO/A2C) policy with an unsquashed Gaussian action; tether "
                           "imports SAC, TD3 and DDPG actors", path)
    raise InteropError("no SAC/TD3/DDPG actor in the state dict (expected actor.mu.* or actor.latent_pi.*)", path)


class _ImportedAgent:
    """What :func:`save_artifact` needs, for imported layers (no normaliser: SB3 keeps none in the zip)."""

    def __init__(self, algorithm: str, layers: list[tuple[np.ndarray, np.ndarray]], source: str) -> None:
        self.algorithm = algorithm
        self._layers = layers
        self.obs_dim = int(layers[0][0].shape[1])
        self.act_dim = int(layers[-1][0].shape[0])
        self.action_low = -np.ones(self.act_dim, np.float32)
        self.action_high = np.ones(self.act_dim, np.float32)
        self.normalizer = None
        self._source = source

    def export_actor_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        return [(np.asarray(w, np.float32), np.asarray(b, np.float32)) for w, b in self._layers]

    def hyperparameters(self) -> dict[str, Any]:
        return {"algorithm": self.algorithm, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "imported_from": self._source, "hidden_sizes": [int(w.shape[0]) for w, _ in self._layers[:-1]]}


def import_sb3(zip_path: str | Path, out_dir: str | Path, robot: Any, task_config: Any,
               overwrite: bool = False) -> dict[str, Any]:
    """Write a tether artifact at ``out_dir`` from an SB3 model zip trained on ``task_config`` with ``robot``."""
    from .tasks import TetherEnv

    zip_path = Path(zip_path)
    state = read_sb3_state_dict(zip_path)
    algorithm, layers = sb3_actor_layers(state, zip_path)
    for i in range(1, len(layers)):
        if layers[i][0].shape[1] != layers[i - 1][0].shape[0]:
            raise InteropError(f"actor layer {i} takes {layers[i][0].shape[1]} inputs, layer {i - 1} gives "
                               f"{layers[i - 1][0].shape[0]}", zip_path)
    if any(not np.isfinite(w).all() or not np.isfinite(b).all() for w, b in layers):
        raise InteropError("the actor's weights contain NaN or Inf", zip_path)
    agent = _ImportedAgent(algorithm, layers, zip_path.name)
    env = TetherEnv(robot, config=task_config)
    try:
        obs_dim = env.observation_space.shape[0]
        if agent.obs_dim != obs_dim or agent.act_dim != robot.nv:
            raise InteropError(f"the policy maps {agent.obs_dim} observations to {agent.act_dim} actions; "
                               f"{robot.name}'s {task_config.task} task has {obs_dim} observations and {robot.nv} "
                               "actions (other robot, task or action mode?)", zip_path)
        extra = {"task": task_config.to_dict(), "imported": {"from": "stable-baselines3", "file": zip_path.name,
                                                             "entry": SB3_POLICY_ENTRY}}
        save_artifact(out_dir, agent, robot_name=robot.name, urdf_sha256=robot.urdf_sha256,
                      joint_names=robot.joint_names, obs_layout=env.obs_layout,
                      action_mode=task_config.action_mode, rate_hz=task_config.control_hz,
                      action_scaling=env.model.action_scaling(), extra=extra, overwrite=overwrite)
    finally:
        env.close()
    return {"artifact": str(out_dir), "algorithm": algorithm, "obs_dim": agent.obs_dim, "act_dim": agent.act_dim,
            "hidden_sizes": [int(w.shape[0]) for w, _ in layers[:-1]], "robot": robot.name,
            "task": task_config.task, "action_mode": task_config.action_mode, "rate_hz": task_config.control_hz}
