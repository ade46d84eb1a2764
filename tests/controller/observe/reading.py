"""Reading what a run published: MCAP files (whole or cut short) and protobuf payloads."""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
from mcap.records import Channel, Footer, Message, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

# A protobuf decoder for each schema by its name and content: the library's own factory
# keys its cache by schema id, and ids are only unique within one file or connection.
_DECODERS: dict[tuple[str, bytes], Callable[[bytes], Any]] = {}


def decode(schema: Schema, encoding: str, data: bytes) -> Any:
    """A message's payload: a protobuf message, or a JSON object."""
    if encoding == "json":
        return json.loads(data)
    key = (schema.name, bytes(schema.data))
    if key not in _DECODERS:
        decoder = DecoderFactory().decoder_for(encoding, schema)
        assert decoder is not None, f"no decoder for {schema.name}"
        _DECODERS[key] = decoder
    return _DECODERS[key](data)


@dataclass
class Recording:
    """Every record of an MCAP file up to where it ends (or was cut off)."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: dict[str, list[Message]] = field(default_factory=lambda: defaultdict(list))
    complete: bool = False

    def schema_of(self, topic: str) -> str:
        """The schema name of ``topic``'s channel."""
        channel = next(c for c in self.channels.values() if c.topic == topic)
        return self.schemas[channel.schema_id].name

    def decoded(self, topic: str) -> list[Any]:
        """``topic``'s messages, decoded, in order."""
        channel = next(c for c in self.channels.values() if c.topic == topic)
        schema = self.schemas[channel.schema_id]
        return [decode(schema, channel.message_encoding, m.data) for m in self.messages[topic]]


def read_recording(path: Path) -> Recording:
    """Read ``path`` record by record, as far as it goes; ``complete`` if it has its footer."""
    out = Recording()
    with path.open("rb") as f:
        try:
            for record in StreamReader(f, emit_chunks=False).records:
                if isinstance(record, Schema):
                    out.schemas[record.id] = record
                elif isinstance(record, Channel):
                    out.channels[record.id] = record
                elif isinstance(record, Message):
                    out.messages[out.channels[record.channel_id].topic].append(record)
                elif isinstance(record, Footer):
                    out.complete = True
        except EndOfFile:
            pass  # a file cut short by a kill: what it holds up to its last chunk
        except RecordLengthLimitExceeded as exc:
            # The chunk being written when the process died: its length is filled in
            # when the chunk is finished, and until then it is all ones.
            if f"CHUNK record has length {2**64 - 1} " not in str(exc):
                raise
    return out
