"""Wire protocol: frame types, topic table, codec, recording files, PROTOCOL_VERSION."""

from protocol.version import PROTOCOL_VERSION

__all__ = ["PROTOCOL_VERSION"]
