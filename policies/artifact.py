"""Policy artifacts: what a trained policy ships as, and the checks that refuse a wrong one.

An artifact is a directory::

    policy.safetensors   actor MLP weights ("actor.layers.{i}.weight" (out, in), ".bias" (out,), float32)
                         + observation normaliser ("obs_norm.mean", "obs_norm.var", (obs_dim,), float64)
    manifest.json        what the weights are for (see ``MANIFEST_VERSION``; :func:`save_artifact`)

Loading never unpickles: the weights are read with ``safetensors.numpy`` only, after their sha256 is
compared with the manifest's. Every inconsistency raises :class:`ArtifactError` with a ``code`` and a
message naming it (missing file, corrupted or truncated weights, hash mismatch, shapes that do not
match the manifest's layer sizes / observation / action dimension, other robot, other joint count or
order, other control rate, unknown algorithm or action mode, unsupported manifest version), so a
deployment stops before anything moves.

The loaded policy runs in numpy (at batch 1 a small MLP costs a fraction of torch's per-call
overhead): ``artifact.act(obs)`` gives the deterministic action in
``[-1, 1]^n``; turning it into torques (action mode and scaling) is the action adapter's job.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import safetensors
import safetensors.numpy

from tether.robots.errors import TetherError

__all__ = [
    "ACTION_MODES",
    "ALGORITHMS",
    "MANIFEST_FILE",
    "MANIFEST_VERSION",
    "WEIGHTS_FILE",
    "ArtifactError",
    "NumpyMLPPolicy",
    "ObsSlice",
    "PolicyArtifact",
    "load_artifact",
    "load_policy",
    "manifest_rate_hz",
    "save_artifact",
    "sha256_file",
]

MANIFEST_VERSION = 1
MANIFEST_FILE = "manifest.json"
WEIGHTS_FILE = "policy.safetensors"
FORMAT = "tether.policy"
ALGORITHMS = ("ddpg", "td3", "sac")
#: the action modes; every one yields a torque vector for the safety layer
ACTION_MODES = ("torque", "gravity_residual", "joint_delta")


class ArtifactError(TetherError, ValueError):
    """A policy artifact was refused. ``code`` says why (machine-readable), the message says what.
    A TetherError: the command line prints it in one line and exits 2.

    Codes: ``missing_file``, ``corrupted_manifest``, ``invalid_manifest``, ``unsupported_version``,
    ``unknown_algorithm``, ``unknown_action_mode``, ``robot_mismatch``, ``urdf_mismatch``,
    ``joint_count_mismatch``, ``joint_order_mismatch``, ``rate_mismatch``, ``obs_layout_mismatch``,
    ``corrupted_weights``, ``hash_mismatch``, ``shape_mismatch``, ``non_finite``.
    """

    def __init__(self, code: str, message: str, path: str | os.PathLike[str] | None = None) -> None:
        self.code = code
        self.path = Path(path) if path is not None else None
        where = f"policy artifact {self.path}: " if self.path is not None else "policy artifact: "
        super().__init__(f"{where}{message} [{code}]")


@dataclass(frozen=True)
class ObsSlice:
    """A named slice ``obs[start : start + size]`` of the observation vector."""

    name: str
    start: int
    size: int

    @property
    def stop(self) -> int:
        return self.start + self.size

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "start": self.start, "size": self.size}


class ExportableAgent(Protocol):
    """What :func:`save_artifact` needs from an agent (DDPG, TD3 and SAC provide it)."""

    algorithm: str
    obs_dim: int
    act_dim: int
    action_low: np.ndarray
    action_high: np.ndarray
    normalizer: Any

    def export_actor_layers(self) -> list[tuple[np.ndarray, np.ndarray]]: ...

    def hyperparameters(self) -> dict[str, Any]: ...


class NumpyMLPPolicy:
    """Deterministic actor in numpy: ``tanh(W_L relu(... relu(W_1 x + b_1)) + b_L)``, ``x`` normalised.

    ``x = clip((obs - mean) / sqrt(var + eps), -clip, clip)`` (skipped for an identity normaliser).
    Accepts ``(obs_dim,)`` or ``(B, obs_dim)``; returns float32 ``(act_dim,)`` / ``(B, act_dim)`` in [-1, 1].
    """

    def __init__(
        self,
        layers: Sequence[tuple[np.ndarray, np.ndarray]],
        obs_mean: np.ndarray | None = None,
        obs_var: np.ndarray | None = None,
        clip: float | None = None,
        eps: float = 1e-8,
    ) -> None:
        # transposed once so each layer is a plain x @ W^T
        self._wt = [np.ascontiguousarray(np.asarray(w, dtype=np.float32).T) for w, _ in layers]
        self._b = [np.asarray(b, dtype=np.float32).copy() for _, b in layers]
        self.obs_dim = self._wt[0].shape[0]
        self.act_dim = self._wt[-1].shape[1]
        self._normalize = obs_mean is not None
        if obs_mean is not None:
            var = np.asarray(obs_var, dtype=np.float64)
            # float32 mean and 1/std computed from the float64 stats, as the training side does
            self._mean = np.asarray(obs_mean, dtype=np.float64).astype(np.float32)
            self._inv_std = (1.0 / np.sqrt(var + eps)).astype(np.float32)
        self._clip = clip

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float32)
        if self._normalize:
            x = (x - self._mean) * self._inv_std
            if self._clip is not None:
                np.clip(x, -self._clip, self._clip, out=x)
        last = len(self._wt) - 1
        for i, (wt, b) in enumerate(zip(self._wt, self._b, strict=True)):
            x = x @ wt
            x += b
            if i < last:
                np.maximum(x, 0.0, out=x)
        return np.tanh(x, out=x)


@dataclass
class PolicyArtifact:
    """A loaded, verified artifact. ``act(obs)`` is the numpy deterministic policy (``[-1, 1]^n``)."""

    path: Path
    manifest: dict[str, Any]
    policy: NumpyMLPPolicy

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.policy(obs)

    __call__ = act

    @property
    def robot_name(self) -> str:
        return str(self.manifest["robot"]["name"])

    @property
    def joint_names(self) -> list[str]:
        return list(self.manifest["joint_names"])

    @property
    def rate_hz(self) -> float:
        return float(self.manifest["rate_hz"])

    @property
    def algorithm(self) -> str:
        return str(self.manifest["algorithm"])

    @property
    def action_mode(self) -> str:
        return str(self.manifest["action"]["mode"])

    @property
    def action_scaling(self) -> dict[str, Any]:
        return dict(self.manifest["action"]["scaling"])

    @property
    def obs_layout(self) -> list[ObsSlice]:
        return [ObsSlice(d["name"], int(d["start"]), int(d["size"])) for d in self.manifest["observation"]["layout"]]

    @property
    def obs_dim(self) -> int:
        return int(self.manifest["observation"]["dim"])

    @property
    def act_dim(self) -> int:
        return int(self.manifest["action"]["dim"])


def sha256_file(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _tether_version() -> str:
    try:
        return metadata.version("tether")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def _layout(obs_layout: Sequence[Any]) -> list[ObsSlice]:
    """Accept ``[(name, size)]``, ``[ObsSlice]`` or ``[{"name", "size"[, "start"]}]``; slices must tile."""
    out: list[ObsSlice] = []
    start = 0
    for item in obs_layout:
        if isinstance(item, ObsSlice):
            name, size, given = item.name, item.size, item.start
        elif isinstance(item, Mapping):
            name, size, given = item["name"], item["size"], item.get("start", start)
        else:
            name, size = item
            given = start
        if int(given) != start or int(size) <= 0:
            raise ValueError(f"observation slice {name!r} must start at {start} and have positive size")
        out.append(ObsSlice(str(name), start, int(size)))
        start += int(size)
    if len({s.name for s in out}) != len(out):
        raise ValueError("observation slice names must be unique")
    return out


def save_artifact(
    out_dir: str | os.PathLike[str],
    agent: ExportableAgent,
    *,
    robot_name: str,
    urdf_sha256: str,
    joint_names: Sequence[str],
    obs_layout: Sequence[Any],
    action_mode: str,
    rate_hz: float,
    action_scaling: Mapping[str, Any] | None = None,
    hyperparameters: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write ``agent``'s deterministic actor (and normaliser) as an artifact directory, atomically.

    Args:
        out_dir: the artifact directory (created; replaced only with ``overwrite=True``).
        agent: a trained DDPG / TD3 / SAC agent.
        robot_name, urdf_sha256: the robot the policy was trained for (hash of its URDF text).
        joint_names: joint order of the action vector (one action per joint).
        obs_layout: named slices tiling the observation, e.g. ``[("q", 7), ("dq", 7), ("target", 3)]``.
        action_mode: one of :data:`ACTION_MODES`.
        rate_hz: control rate the policy was trained at (Hz).
        action_scaling: JSON-able parameters of the action adapter (e.g. ``{"tau_max": [...]}``).
        hyperparameters: JSON-able training settings (default: ``agent.hyperparameters()``).
        extra: any other JSON-able metadata (task name, eval results...).
    Returns:
        ``Path(out_dir)``.
    """
    out = Path(out_dir)
    if agent.algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {agent.algorithm!r}")
    if action_mode not in ACTION_MODES:
        raise ValueError(f"unknown action mode {action_mode!r}; expected one of {ACTION_MODES}")
    joint_names = [str(j) for j in joint_names]
    if len(joint_names) != agent.act_dim:
        raise ValueError(f"{len(joint_names)} joint names for an action of size {agent.act_dim}")
    layout = _layout(obs_layout)
    obs_dim = sum(s.size for s in layout)
    if obs_dim != agent.obs_dim:
        raise ValueError(f"observation layout covers {obs_dim} values, the agent takes {agent.obs_dim}")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError("rate_hz must be positive")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (pass overwrite=True)")

    layers = agent.export_actor_layers()
    tensors: dict[str, np.ndarray] = {}
    for i, (w, b) in enumerate(layers):
        tensors[f"actor.layers.{i}.weight"] = np.ascontiguousarray(w, dtype=np.float32)
        tensors[f"actor.layers.{i}.bias"] = np.ascontiguousarray(b, dtype=np.float32)
    norm = agent.normalizer
    if norm is not None:
        st = norm.state_dict()
        tensors["obs_norm.mean"], tensors["obs_norm.var"] = st["mean"], st["var"]
        normalization = {"kind": "running_mean_std", "clip": norm.clip, "eps": norm.eps, "count": norm.count}
    else:
        tensors["obs_norm.mean"] = np.zeros(agent.obs_dim, dtype=np.float64)
        tensors["obs_norm.var"] = np.ones(agent.obs_dim, dtype=np.float64)
        normalization = {"kind": "identity", "clip": None, "eps": 0.0, "count": 0.0}
    sizes = [int(layers[0][0].shape[1])] + [int(w.shape[0]) for w, _ in layers]

    manifest: dict[str, Any] = {
        "format": FORMAT,
        "manifest_version": MANIFEST_VERSION,
        "tether_version": _tether_version(),
        "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "robot": {"name": str(robot_name), "urdf_sha256": str(urdf_sha256)},
        "joint_names": joint_names,
        "rate_hz": float(rate_hz),
        "observation": {"dim": obs_dim, "layout": [s.to_dict() for s in layout], "normalization": normalization},
        "action": {
            "mode": action_mode,
            "dim": agent.act_dim,
            "range": [-1.0, 1.0],  # what the network outputs; the adapter maps it with "scaling"
            "scaling": dict(action_scaling or {}),
            "train_low": np.asarray(agent.action_low, dtype=float).tolist(),
            "train_high": np.asarray(agent.action_high, dtype=float).tolist(),
        },
        "network": {"kind": "mlp", "layers": sizes, "activation": "relu", "output_activation": "tanh"},
        "algorithm": agent.algorithm,
        "hyperparameters": dict(hyperparameters) if hyperparameters is not None else agent.hyperparameters(),
        "weights": {"file": WEIGHTS_FILE, "sha256": ""},
        "extra": dict(extra or {}),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        safetensors.numpy.save_file(tensors, str(tmp / WEIGHTS_FILE))
        manifest["weights"]["sha256"] = sha256_file(tmp / WEIGHTS_FILE)
        (tmp / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2, allow_nan=False) + "\n")
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


# --------------------------------------------------------------------------------------- loading
def _reject_constant(name: str) -> float:
    raise ValueError(f"non-standard JSON constant {name}")


def _get(m: Mapping[str, Any], key: str, typ: type | tuple[type, ...], path: Path, where: str = "") -> Any:
    if not isinstance(m, Mapping) or key not in m:
        raise ArtifactError("invalid_manifest", f"manifest lacks '{where}{key}'", path)
    v = m[key]
    if not isinstance(v, typ) or (isinstance(v, bool) and bool not in (typ if isinstance(typ, tuple) else (typ,))):
        raise ArtifactError("invalid_manifest", f"manifest '{where}{key}' has type {type(v).__name__}", path)
    return v


def load_artifact(
    path: str | os.PathLike[str],
    *,
    expect_robot: str | None = None,
    expect_urdf_sha256: str | None = None,
    expect_joint_names: Sequence[str] | None = None,
    expect_rate_hz: float | None = None,
    expect_obs_layout: Sequence[Any] | None = None,
) -> PolicyArtifact:
    """Load and verify an artifact; raise :class:`ArtifactError` on the first inconsistency.

    ``expect_*`` are what the deployment target is: the robot's name and URDF hash, its joint order,
    the control loop's rate (Hz, compared to 1e-9 relative) and the task's observation layout.
    Never unpickles: only JSON and ``safetensors.numpy`` are read.
    """
    root = Path(path)
    mpath = root / MANIFEST_FILE
    if not root.is_dir():
        raise ArtifactError("missing_file", "directory does not exist", root)
    if not mpath.is_file():
        raise ArtifactError("missing_file", f"{MANIFEST_FILE} is missing", root)
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"), parse_constant=_reject_constant)
    except (ValueError, UnicodeDecodeError) as e:
        raise ArtifactError("corrupted_manifest", f"{MANIFEST_FILE} is not valid JSON ({e})", root) from None
    if not isinstance(manifest, dict):
        raise ArtifactError("corrupted_manifest", f"{MANIFEST_FILE} is not a JSON object", root)

    # ---- version and vocabulary
    if manifest.get("format") != FORMAT:
        raise ArtifactError("invalid_manifest", f"format is {manifest.get('format')!r}, expected {FORMAT!r}", root)
    version = manifest.get("manifest_version")
    if version != MANIFEST_VERSION or isinstance(version, bool):
        raise ArtifactError(
            "unsupported_version", f"manifest version {version!r} is not supported (this tether reads 1)", root
        )
    algorithm = _get(manifest, "algorithm", str, root)
    if algorithm not in ALGORITHMS:
        raise ArtifactError("unknown_algorithm", f"unknown algorithm {algorithm!r} (known: {ALGORITHMS})", root)
    action = _get(manifest, "action", dict, root)
    mode = _get(action, "mode", str, root, "action.")
    if mode not in ACTION_MODES:
        raise ArtifactError("unknown_action_mode", f"unknown action mode {mode!r} (known: {ACTION_MODES})", root)
    act_dim = _get(action, "dim", int, root, "action.")
    _get(action, "scaling", dict, root, "action.")

    # ---- does it belong to this robot / loop?
    robot = _get(manifest, "robot", dict, root)
    robot_name = _get(robot, "name", str, root, "robot.")
    urdf_sha = _get(robot, "urdf_sha256", str, root, "robot.")
    joints = _get(manifest, "joint_names", list, root)
    rate = _get(manifest, "rate_hz", (int, float), root)
    if expect_robot is not None and robot_name != expect_robot:
        raise ArtifactError(
            "robot_mismatch", f"trained for robot {robot_name!r}, refusing to run it on {expect_robot!r}", root
        )
    if expect_urdf_sha256 is not None and urdf_sha != expect_urdf_sha256:
        raise ArtifactError(
            "urdf_mismatch",
            f"trained on URDF sha256 {urdf_sha[:12]}..., this robot's URDF is {expect_urdf_sha256[:12]}...",
            root,
        )
    if expect_joint_names is not None:
        expected = [str(j) for j in expect_joint_names]
        if len(joints) != len(expected):
            raise ArtifactError(
                "joint_count_mismatch", f"policy has {len(joints)} joints, the robot has {len(expected)}", root
            )
        if joints != expected:
            i = next(k for k, (a, b) in enumerate(zip(joints, expected, strict=True)) if a != b)
            raise ArtifactError(
                "joint_order_mismatch",
                f"joint {i} is {joints[i]!r} in the policy but {expected[i]!r} on the robot "
                f"(policy order {joints}, robot order {expected})",
                root,
            )
    if expect_rate_hz is not None and not math.isclose(float(rate), float(expect_rate_hz), rel_tol=1e-9):
        raise ArtifactError(
            "rate_mismatch",
            f"trained at {float(rate):g} Hz, the control loop runs at {float(expect_rate_hz):g} Hz",
            root,
        )
    if len(joints) != act_dim:
        raise ArtifactError("shape_mismatch", f"{len(joints)} joint names but action dim {act_dim}", root)

    # ---- observation layout and network shape, from the manifest alone
    obs = _get(manifest, "observation", dict, root)
    obs_dim = _get(obs, "dim", int, root, "observation.")
    try:
        layout = _layout(_get(obs, "layout", list, root, "observation."))
    except (ValueError, KeyError, TypeError) as e:
        raise ArtifactError("invalid_manifest", f"observation layout is malformed ({e})", root) from None
    if sum(s.size for s in layout) != obs_dim:
        raise ArtifactError(
            "shape_mismatch", f"observation layout covers {sum(s.size for s in layout)} values, dim is {obs_dim}", root
        )
    if expect_obs_layout is not None:
        want = _layout(expect_obs_layout)
        if [(s.name, s.size) for s in want] != [(s.name, s.size) for s in layout]:
            raise ArtifactError(
                "obs_layout_mismatch",
                f"policy observation layout {[(s.name, s.size) for s in layout]} differs from the task's "
                f"{[(s.name, s.size) for s in want]}",
                root,
            )
    norm = _get(obs, "normalization", dict, root, "observation.")
    kind = _get(norm, "kind", str, root, "observation.normalization.")
    if kind not in ("running_mean_std", "identity"):
        raise ArtifactError("invalid_manifest", f"unknown normalization kind {kind!r}", root)
    net = _get(manifest, "network", dict, root)
    sizes = _get(net, "layers", list, root, "network.")
    if (
        net.get("kind") != "mlp"
        or net.get("activation") != "relu"
        or net.get("output_activation") != "tanh"
        or len(sizes) < 2
        or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in sizes)
    ):
        raise ArtifactError("invalid_manifest", f"unsupported network description {net}", root)
    if sizes[0] != obs_dim or sizes[-1] != act_dim:
        raise ArtifactError(
            "shape_mismatch",
            f"network maps {sizes[0]} -> {sizes[-1]} but the observation has {obs_dim} and the action {act_dim} values",
            root,
        )

    # ---- the weights: present, parseable, the very file the manifest describes, right shapes
    weights = _get(manifest, "weights", dict, root)
    wname = _get(weights, "file", str, root, "weights.")
    want_sha = _get(weights, "sha256", str, root, "weights.")
    wpath = root / wname
    if Path(wname).name != wname:
        raise ArtifactError("invalid_manifest", f"weights file name {wname!r} must be a bare file name", root)
    if not wpath.is_file():
        raise ArtifactError("missing_file", f"weights file {wname} is missing", root)
    data = wpath.read_bytes()
    try:
        tensors = safetensors.numpy.load(data)
    except (safetensors.SafetensorError, ValueError, OSError, KeyError, TypeError) as e:
        # KeyError: a dtype numpy has no name for (bf16, fp8), as safetensors reports it
        raise ArtifactError("corrupted_weights", f"{wname} is corrupted or truncated, or of a dtype numpy cannot "
                            f"hold ({type(e).__name__}: {e})", root) from None
    got_sha = hashlib.sha256(data).hexdigest()
    if got_sha != want_sha:
        raise ArtifactError(
            "hash_mismatch",
            f"{wname} has sha256 {got_sha[:12]}..., the manifest says {want_sha[:12]}... (weights modified or swapped)",
            root,
        )
    n_layers = len(sizes) - 1
    expected_shapes: dict[str, tuple[int, ...]] = {}
    for i in range(n_layers):
        expected_shapes[f"actor.layers.{i}.weight"] = (sizes[i + 1], sizes[i])
        expected_shapes[f"actor.layers.{i}.bias"] = (sizes[i + 1],)
    expected_shapes["obs_norm.mean"] = expected_shapes["obs_norm.var"] = (obs_dim,)
    missing = sorted(set(expected_shapes) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected_shapes))
    if missing or unexpected:
        raise ArtifactError(
            "shape_mismatch", f"tensors do not match the manifest: missing {missing}, unexpected {unexpected}", root
        )
    for name, shape in expected_shapes.items():
        t = tensors[name]
        if t.shape != shape:
            raise ArtifactError(
                "shape_mismatch", f"tensor {name} has shape {t.shape}, the manifest implies {shape}", root
            )
        if t.dtype.kind != "f":
            raise ArtifactError("shape_mismatch", f"tensor {name} has dtype {t.dtype}, expected float", root)
        if not np.all(np.isfinite(t)):
            raise ArtifactError("non_finite", f"tensor {name} contains NaN or Inf", root)
    if np.any(tensors["obs_norm.var"] < 0):
        raise ArtifactError("non_finite", "obs_norm.var has negative entries", root)

    layers = [(tensors[f"actor.layers.{i}.weight"], tensors[f"actor.layers.{i}.bias"]) for i in range(n_layers)]
    if kind == "identity":
        policy = NumpyMLPPolicy(layers)
    else:
        clip = norm.get("clip")
        eps = norm.get("eps", 1e-8)
        if not isinstance(eps, (int, float)) or (clip is not None and not isinstance(clip, (int, float))):
            raise ArtifactError("invalid_manifest", "normalization clip/eps must be numbers", root)
        # (obs - mean) / sqrt(var + eps), clipped to +-clip: a negative eps gives NaN, clip <= 0 a constant
        if isinstance(eps, bool) or not (math.isfinite(eps) and 0 < eps <= 1.0):
            raise ArtifactError("invalid_manifest", f"normalization eps must be in (0, 1], got {eps!r}", root)
        if clip is not None and (isinstance(clip, bool) or not (math.isfinite(clip) and clip > 0)):
            raise ArtifactError("invalid_manifest", f"normalization clip must be > 0 and finite, got {clip!r}", root)
        policy = NumpyMLPPolicy(
            layers, tensors["obs_norm.mean"], tensors["obs_norm.var"], None if clip is None else float(clip), float(eps)
        )
    return PolicyArtifact(root, manifest, policy)


# --------------------------------------------------------------------------------------- deployment
def manifest_rate_hz(path: str | os.PathLike[str]) -> float | None:
    """The control rate an artifact directory was trained at, or None if it has no readable manifest
    (a quick look for defaults, e.g. ``tether deploy``'s ``--rate``; :func:`load_artifact` does the checks)."""
    try:
        manifest = json.loads((Path(path) / MANIFEST_FILE).read_text(encoding="utf-8"))
        rate = manifest["rate_hz"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if isinstance(rate, bool) or not isinstance(rate, int | float) or not math.isfinite(rate) or rate <= 0:
        return None
    return float(rate)


def load_policy(path: str | os.PathLike[str], *, robot: Any, rate_hz: float, seed: int = 0) -> Any:
    """A runtime :class:`tether.runtime.policy.Policy` running the artifact at ``path`` on ``robot``
    at ``rate_hz``: observation built as the task's env builds it, numpy actor, action adapter -> torque.

    Refuses (:class:`ArtifactError`) an artifact for another robot, URDF, joint order or count, rate,
    a task/observation layout this tether cannot rebuild, or corrupted / tampered files, before
    anything moves. See :mod:`tether.policies.deploy`.
    """
    from .deploy import ArtifactPolicy

    return ArtifactPolicy.load(path, robot, rate_hz, seed)
