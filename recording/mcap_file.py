"""softfuse messages in MCAP files (https://mcap.dev), with the ``mcap`` library.

One channel per key (the topic is the full key, ``softfuse/{robot}/...``), one schema per
message type: its JSON Schema (msgspec.json.schema), encoding ``jsonschema``; messages are
encoded as JSON (MCAP's well-known ``json`` message encoding; it has no MessagePack encoding).
Foxglove and rerun open such files as they are. JSON of a softfuse message is lossless:
msgspec writes the shortest round-tripping form of every float, and reading a message back
re-encodes to exactly the MessagePack bytes that were on the wire. Log time is when the message
was received (or, for an import, its acquisition time); publish time is its ``t_ns``; the MCAP
sequence is its ``seq``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import msgspec
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from schemas import Message, keys

LIBRARY = "softfuse"


class RecordingError(ValueError):
    """A recording that cannot be read: names the file and what is wrong."""


@dataclass(frozen=True, slots=True)
class Recorded:
    """One message of a recording."""

    key: str
    message: Message
    log_time_ns: int


class RecordingWriter:
    """Write softfuse messages to an MCAP file; ``close()`` (or ``with``) finishes it."""

    def __init__(self, path: str | Path | BinaryIO) -> None:
        self._own = not hasattr(path, "write")
        self._stream = open(path, "wb") if self._own else path  # noqa: SIM115
        self._writer = Writer(self._stream, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=LIBRARY)
        self._schemas: dict[type, int] = {}
        self._channels: dict[str, int] = {}
        self._encoder = msgspec.json.Encoder()
        self.count = 0
        self._closed = False

    def _channel(self, key: str, cls: type[Message]) -> int:
        channel = self._channels.get(key)
        if channel is None:
            schema = self._schemas.get(cls)
            if schema is None:
                schema = self._writer.register_schema(
                    name=f"softfuse.{cls.__name__}", encoding="jsonschema",
                    data=msgspec.json.encode(msgspec.json.schema(cls)))
                self._schemas[cls] = schema
            channel = self._writer.register_channel(topic=key, message_encoding="json",
                                                    schema_id=schema)
            self._channels[key] = channel
        return channel

    def write(self, key: str, message: Message, log_time_ns: int | None = None) -> None:
        """Append ``message`` received on the full key ``key``."""
        channel = self._channel(key, type(message))
        self._writer.add_message(
            channel_id=channel, log_time=message.t_ns if log_time_ns is None else log_time_ns,
            data=self._encoder.encode(message), publish_time=message.t_ns,
            sequence=message.seq & 0xFFFFFFFF)
        self.count += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        if self._own:
            self._stream.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_recording(path: str | Path, topics: list[str] | None = None) -> Iterator[Recorded]:
    """Every message of a softfuse MCAP file in the order written (received), decoded and
    validated.

    Raises
    ------
    RecordingError
        The file is missing, not MCAP, or a message does not decode as its key's type.
    """
    source = str(path)
    try:
        stream = open(path, "rb")  # noqa: SIM115
    except OSError as exc:
        raise RecordingError(f"{source}: cannot open: {exc.strerror}") from None
    decoders: dict[str, msgspec.json.Decoder] = {}
    with stream:
        try:
            reader = make_reader(stream)
            for _schema, channel, record in reader.iter_messages(topics=topics,
                                                                 log_time_order=False):
                decoder = decoders.get(channel.topic)
                if decoder is None:
                    try:
                        cls = keys.message_type(channel.topic)
                    except KeyError:
                        raise RecordingError(f"{source}: channel {channel.topic!r} is not a "
                                             "softfuse key") from None
                    decoder = decoders[channel.topic] = msgspec.json.Decoder(cls)
                try:
                    message = decoder.decode(record.data)
                except (msgspec.ValidationError, msgspec.DecodeError, ValueError) as exc:
                    raise RecordingError(f"{source}: {channel.topic} at log time "
                                         f"{record.log_time}: {exc}") from None
                yield Recorded(channel.topic, message, record.log_time)
        except RecordingError:
            raise
        except Exception as exc:  # noqa: BLE001 - the mcap library's errors have no common base
            raise RecordingError(f"{source}: not a readable MCAP file: {exc}") from None
