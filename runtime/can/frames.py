"""python-can glue: MIT payloads as ``can.Message`` and back.

MIT frames use standard (11-bit) ids and 8 data bytes, classic or CAN FD (Damiao). With FD the
bit-rate switch is on whenever the bus has a data bitrate above the nominal one.
"""

from __future__ import annotations

import can

from .mit import MIT_FRAME_BYTES, FrameError, FrameErrorReason

__all__ = ["Payload", "make_message", "message_payload"]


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
