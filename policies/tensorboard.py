"""Training curves as TensorBoard scalars (``tether train --tensorboard DIR``; optional dependency).

The writer is torch's ``SummaryWriter`` (it needs the ``tensorboard`` package: ``pip install
'tether[tensorboard]'``). Tags are the Rerun entity paths without the leading slash
(``train/return``, ``eval/success_rate``...), steps are env steps; the run's settings go in as text.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


class TensorBoardMissing(ImportError):
    """``--tensorboard`` without the tensorboard package."""


def check_available() -> None:
    """Raise TensorBoardMissing (one line) unless torch can write TensorBoard events here."""
    try:
        import tensorboard  # noqa: F401
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401
    except ImportError:
        raise TensorBoardMissing("--tensorboard needs the tensorboard package: pip install 'tether[tensorboard]'"
                                 ) from None


def open_writer(log_dir: str | Path, run_info: dict[str, Any]) -> Any:
    """A SummaryWriter in ``log_dir`` with the run's settings logged as text."""
    check_available()
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(log_dir=str(log_dir))
    writer.add_text("run_info", "```\n" + json.dumps(run_info, indent=1, default=str) + "\n```", 0)
    return writer


def read_scalars(log_dir: str | Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar series in ``log_dir``'s event files, read with tensorboard's own reader: {tag: [(step, value)]}."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out: dict[str, list[tuple[int, float]]] = {}
    for events in sorted(Path(log_dir).glob("events.out.tfevents.*")):
        acc = EventAccumulator(str(events), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            out.setdefault(tag, []).extend((int(e.step), float(e.value)) for e in acc.Scalars(tag))
    return {k: sorted(v) for k, v in out.items()}
