"""``--foxglove HOST:PORT``: what is an address, and what is loopback."""

from __future__ import annotations

import argparse

import pytest

from controller.cli.observe_flags import DEFAULT_ADDRESS, address, is_loopback


def test_addresses_parse_with_their_port() -> None:
    assert address("127.0.0.1:8765") == DEFAULT_ADDRESS
    assert address("[::1]:9000") == ("::1", 9000)
    assert address("localhost:0") == ("localhost", 0)  # 0: any free port
    for bad in ("127.0.0.1", ":8765", "127.0.0.1:x", "127.0.0.1:65536", "127.0.0.1:-1"):
        with pytest.raises(argparse.ArgumentTypeError, match="HOST:PORT"):
            address(bad)


def test_only_the_loopback_interface_counts_as_loopback() -> None:
    assert is_loopback("127.0.0.1") and is_loopback("127.5.0.1") and is_loopback("::1")
    assert is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.0.2.7") and not is_loopback("::")
    assert not is_loopback("robot.example")  # a name may point anywhere
