"""``nomad-learn keygen --out DIR``: the operator's deployment signing key pair."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from controller.cli.commands import SUMMARIES
from controller.fleet.signing import generate_keypair, key_id, load_public_key


def register(subparsers: Any) -> None:
    """Add ``keygen``."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "keygen",
        help=SUMMARIES["keygen"],
        description=(
            "Write DIR/deploy.key (private, mode 600: keep it on the operator's machine) "
            "and DIR/deploy.pub (give it to robots: run --trust DIR/deploy.pub)."
        ),
    )
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="key directory")
    parser.add_argument("--force", action="store_true", help="replace an existing key pair")
    parser.add_argument("--json", action="store_true", help="print paths and key id as JSON")
    parser.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Create the key pair and say where it is."""
    private_path, public_path = generate_keypair(args.out, overwrite=args.force)
    kid = key_id(load_public_key(public_path))
    if args.json:
        print(
            json.dumps(
                {"private_key": str(private_path), "public_key": str(public_path), "key_id": kid}
            )
        )
    else:
        print(f"private key: {private_path} (mode 600, keep it secret)", file=sys.stderr)
        print(f"public key:  {public_path} (key id {kid})", file=sys.stderr)
        print(f"robots trust it with: nomad-learn run ... --trust {public_path}", file=sys.stderr)
    return 0
