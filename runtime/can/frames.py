"""python-can glue: MIT payloads as ``can.Message`` and back.

MIT frames use standard (11-bit) ids and 8 data bytes, classic or CAN FD (Damiao). With FD the
bit-rate switch is on whenever the bus has a data bitrate above the nominal one.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
from can.util import channel2int

from .mit import MIT_FRAME_BYTES, FrameError, FrameErrorReason

__all__ = ["AscWriter", "Payload", "make_message", "message_payload", "open_can_logger", "read_can_log"]


class Payload(bytearray):
    """A frame's data bytes (``can.Message`` keeps a bytearray subclass as it is) with a cheap deep copy.

    python-can's ``virtual`` bus deep-copies every frame for each receiver; for a plain bytearray
    ``copy.deepcopy`` takes the generic reduce path (most of what a frame's copy costs), here it is
    one ``bytearray`` copy: a saving on every frame of every control tick in HIL, where the
    controller and the simulated motors share one interpreter. Real buses
    never copy: the type is just a bytearray to them.
    """

    __slots__ = ()

    def __deepcopy__(self, memo: object) -> Payload:
        return Payload(self)


def make_message(arbitration_id: int, data: bytes, fd: bool = False, bitrate_switch: bool | None = None) -> can.Message:
    """A ``can.Message`` with an 11-bit id carrying ``data`` (classic, or FD with ``fd``).

    ``bitrate_switch`` defaults to ``fd`` (send the data phase at the data bitrate).
    """
    if not 0 <= arbitration_id <= 0x7FF:
        raise ValueError(f"MIT frames use 11-bit ids, got 0x{arbitration_id:X}")
    if not fd and len(data) > 8:
        raise ValueError(f"classic CAN carries at most 8 bytes, got {len(data)}")
    return can.Message(
        arbitration_id=arbitration_id,
        data=Payload(data),
        is_extended_id=False,
        is_fd=fd,
        bitrate_switch=fd if bitrate_switch is None else (fd and bitrate_switch),
    )


def message_payload(msg: can.Message, arbitration_id: int | None = None) -> bytes:
    """The data bytes of an MIT frame, checking it is a standard data frame (and, if given, its id).

    Raises FrameError (UNKNOWN_ID for a wrong / extended id or a remote / error frame, SHORT_FRAME
    for a DLC under 8). A longer FD payload is cut to 8 bytes only if the rest is padding (zeros).
    """
    if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
        kind = "extended-id" if msg.is_extended_id else "remote" if msg.is_remote_frame else "error"
        raise FrameError(FrameErrorReason.UNKNOWN_ID, f"{kind} frame 0x{msg.arbitration_id:X} is not an MIT frame")
    if arbitration_id is not None and msg.arbitration_id != arbitration_id:
        raise FrameError(
            FrameErrorReason.UNKNOWN_ID,
            f"frame on id 0x{msg.arbitration_id:03X}, expected 0x{arbitration_id:03X}",
        )
    data = bytes(msg.data)
    if len(data) > MIT_FRAME_BYTES and msg.is_fd and not any(data[MIT_FRAME_BYTES:]):
        data = data[:MIT_FRAME_BYTES]
    return data


class AscWriter(can.ASCWriter):
    """python-can's .asc writer, keeping an error frame's id and data (its own writes ``ErrorFrame``
    alone, which reads back as id 0): ``<t> <ch>  ErrorFrame <id>x d <n> <bytes>``."""

    def on_message_received(self, msg: can.Message) -> None:
        if not msg.is_error_frame:
            super().on_message_received(msg)
            return
        ch = channel2int(msg.channel)
        channel = self.channel if ch is None else ch + 1  # as the writer numbers channels (from 1)
        data = bytes(msg.data)
        self.log_event(f"{channel}  ErrorFrame {msg.arbitration_id:X}x d {len(data)} {data.hex(' ').upper()}".rstrip(),
                       msg.timestamp)


class _AscReader(can.ASCReader):
    """python-can's .asc reader, reading back the error frame id and data :class:`AscWriter` writes."""

    def _process_classic_can_frame(self, line: str, msg_kwargs: dict[str, Any]) -> can.Message:
        parts = line.split()
        if parts and parts[0].lower() == "errorframe" and len(parts) >= 4 and parts[2] == "d":
            ident = parts[1]
            msg_kwargs.update(is_error_frame=True, is_extended_id=ident.lower().endswith("x"),
                              arbitration_id=int(ident.rstrip("xX"), 16),
                              data=bytearray(int(b, 16) for b in parts[4:4 + int(parts[3])]))
            return can.Message(**msg_kwargs)
        return super()._process_classic_can_frame(line, msg_kwargs)


def open_can_logger(path: str | Path) -> can.Listener:
    """``can.Logger(path)``, with :class:`AscWriter` for .asc (error frames keep their id)."""
    if Path(path).suffix.lower() == ".asc":
        return AscWriter(str(path))
    return can.Logger(str(path))


def read_can_log(path: str | Path) -> Iterator[can.Message]:
    """The frames of a CAN log (``can.LogReader``; an .asc's error frames with their id and data)."""
    if Path(path).suffix.lower() == ".asc":
        return iter(_AscReader(str(path)))
    return iter(can.LogReader(str(path)))
