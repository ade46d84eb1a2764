"""Deployment keys and envelopes: who can sign, what a robot can verify."""

from __future__ import annotations

import argparse
import json
import os
import stat
from pathlib import Path

import msgpack
import pytest

from controller.cli.commands.keygen import handler as keygen_handler
from controller.fleet.signing import (
    DigestMismatchError,
    KeyFileError,
    MalformedEnvelopeError,
    UntrustedSignatureError,
    generate_keypair,
    load_private_key,
    load_public_key,
    load_trusted_keys,
    sign_policy,
    verify_envelope,
)


def test_keygen_private_key_is_mode_600_even_with_an_open_umask(tmp_path: Path) -> None:
    old = os.umask(0)
    try:
        private, public = generate_keypair(tmp_path / "keys")
    finally:
        os.umask(old)
    assert stat.S_IMODE(private.stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "keys").stat().st_mode) & 0o077 == 0
    assert public.read_bytes().startswith(b"-----BEGIN PUBLIC KEY-----")
    load_private_key(private)
    load_public_key(public)


def test_keygen_refuses_to_overwrite_and_replaces_with_force(tmp_path: Path) -> None:
    private, public = generate_keypair(tmp_path)
    before = public.read_bytes()
    with pytest.raises(KeyFileError, match="already exists"):
        generate_keypair(tmp_path)
    generate_keypair(tmp_path, overwrite=True)
    assert public.read_bytes() != before
    assert stat.S_IMODE(private.stat().st_mode) == 0o600


def test_private_key_readable_by_others_is_refused(tmp_path: Path) -> None:
    private, _ = generate_keypair(tmp_path)
    private.chmod(0o644)
    with pytest.raises(KeyFileError, match="chmod 600"):
        load_private_key(private)


def test_public_key_file_that_is_not_a_key_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "deploy.pub"
    bad.write_text("not a key\n")
    with pytest.raises(KeyFileError, match="not a PEM public key"):
        load_public_key(bad)


@pytest.fixture
def keys(tmp_path: Path) -> tuple[Path, Path, Path]:
    private, public = generate_keypair(tmp_path / "op")
    _, other_public = generate_keypair(tmp_path / "other")
    return private, public, other_public


def test_envelope_round_trip(keys: tuple[Path, Path, Path]) -> None:
    private, public, _ = keys
    env = sign_policy(load_private_key(private), robot_id="r1", version=7, policy=b"POLICY")
    signed = verify_envelope(env, load_trusted_keys([public]))
    assert (signed.robot_id, signed.version, signed.policy, signed.rollback) == (
        "r1",
        7,
        b"POLICY",
        False,
    )


def test_envelope_signed_by_an_untrusted_key_is_refused(keys: tuple[Path, Path, Path]) -> None:
    private, _, other_public = keys
    env = sign_policy(load_private_key(private), robot_id="r1", version=1, policy=b"P")
    with pytest.raises(UntrustedSignatureError):
        verify_envelope(env, load_trusted_keys([other_public]))
    with pytest.raises(UntrustedSignatureError, match="trusts no"):
        verify_envelope(env, {})


def test_tampered_body_is_refused(keys: tuple[Path, Path, Path]) -> None:
    private, public, _ = keys
    env = msgpack.unpackb(
        sign_policy(load_private_key(private), robot_id="r1", version=1, policy=b"P")
    )
    body = msgpack.unpackb(env["body"])
    body["robot_id"] = "r2"  # re-aim a valid deployment at another robot
    env["body"] = msgpack.packb(body)
    with pytest.raises(UntrustedSignatureError):
        verify_envelope(msgpack.packb(env), load_trusted_keys([public]))


def test_digest_mismatch_is_refused_even_when_signed(keys: tuple[Path, Path, Path]) -> None:
    private, public, _ = keys
    key = load_private_key(private)
    body = msgpack.packb(
        {
            "robot_id": "r1",
            "version": 1,
            "policy_sha256": "0" * 64,
            "policy": b"P",
            "rollback": False,
            "deployment_id": "x",
        }
    )
    env = msgpack.packb(
        {"format": "nomad-learn/deploy", "key_id": "k", "body": body, "signature": key.sign(body)}
    )
    with pytest.raises(DigestMismatchError):
        verify_envelope(env, load_trusted_keys([public]))


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xff\xfe garbage",
        msgpack.packb([1, 2, 3]),
        msgpack.packb({"format": "something-else"}),
        msgpack.packb(
            {"format": "nomad-learn/deploy", "body": "str", "signature": b"", "key_id": ""}
        ),
        b"\x92" * 100_000,  # deeply nested arrays
    ],
)
def test_garbage_is_malformed(keys: tuple[Path, Path, Path], payload: bytes) -> None:
    _, public, _ = keys
    with pytest.raises(MalformedEnvelopeError):
        verify_envelope(payload, load_trusted_keys([public]))


def test_keygen_command_prints_paths_and_key_id(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert keygen_handler(argparse.Namespace(out=tmp_path / "k", force=False, json=True)) == 0
    out = json.loads(capsys.readouterr().out)
    assert Path(out["private_key"]) == tmp_path / "k" / "deploy.key"
    assert len(out["key_id"]) == 16
