"""Reading an MCAP stream that may have been cut off: its records in order, up to
the first one that cannot be read.

A file whose writer was killed (kill -9, power loss) ends mid-record and has no
footer; everything before its last complete chunk is still good. Damage (a bad
CRC, a broken zstd frame, garbage) ends the readable part too, but is reported
as damage. Both the run-log reader and the recording reader use this.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from typing import Any, BinaryIO

from mcap.exceptions import EndOfFile
from mcap.stream_reader import StreamReader

__all__ = ["ReadableRecords"]


class ReadableRecords:
    """The records of ``stream`` (``size`` bytes long), CRCs checked, in order.

    Iterate once. Afterwards :attr:`error` is None when the stream ended cleanly,
    else the exception that ended the readable part, and :attr:`cut_off` tells a
    stream that ran out of bytes mid-record (a write cut off) from damage;
    :attr:`stopped_at` is the stream position where reading stopped.
    """

    def __init__(self, stream: BinaryIO, size: int) -> None:
        self._stream = stream
        self._size = size
        self.error: BaseException | None = None
        self.cut_off = False
        self.stopped_at = 0

    def __iter__(self) -> Iterator[Any]:
        records = iter(StreamReader(self._stream, validate_crcs=True).records)
        while True:
            try:
                rec = next(records)
            except StopIteration:
                return
            except Exception as e:  # noqa: BLE001 - any parser failure ends the readable data
                self.error = e
                self.stopped_at = self._stream.tell()
                self.cut_off = isinstance(e, (EndOfFile, struct.error)) or self.stopped_at >= self._size
                return
            yield rec
