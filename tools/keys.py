"""prosip-keys: make ZeroMQ CURVE key pairs for an encrypted, authenticated pose stream.

The daemon serves with its secret key and accepts only clients whose public keys are in an
authorised-keys folder; each client needs the daemon's public key and its own key pair. The files
are pyzmq's own certificate format (zmq.auth.create_certificates), so zmq tooling reads them too.
"""

from __future__ import annotations

import argparse
import os
import re
import tempfile
from pathlib import Path

import zmq
import zmq.auth

from prosip.cli import add_version_argument
from prosip.errors import ProsipError, cli_entry
from prosip.outputs import OutputPathError, make_output_folder

_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")


def make_keypair(directory: Path, name: str) -> tuple[Path, Path]:
    """Write NAME.key (public) and NAME.key_secret (owner-only) into directory.

    The pair is made in a private temporary folder inside `directory` and moved into place only when both
    files are complete: a full disk must not leave an empty key that every later run refuses to overwrite.
    """
    if not _NAME.match(name):
        raise ProsipError(f"key name {name!r}: use letters, digits, '.', '_' or '-' only")
    if not zmq.has("curve"):
        raise ProsipError("this libzmq was built without CURVE support")
    make_output_folder(directory, "the keys")
    targets = (directory / f"{name}.key", directory / f"{name}.key_secret")
    for target in targets:
        if target.exists():
            raise ProsipError(f"{target}: already exists (refusing to overwrite a key)")
    try:
        with tempfile.TemporaryDirectory(dir=directory, prefix=".prosip-keys-") as tmp:
            public, secret = zmq.auth.create_certificates(tmp, name)
            os.chmod(secret, 0o600)
            for made, target in zip((public, secret), targets, strict=True):
                os.replace(made, target)
    except OSError as exc:
        raise OutputPathError(directory, f"cannot write the keys ({exc.strerror or exc})") from None
    return targets


def main(argv: list[str] | None = None) -> int:
    return _main(argv)


@cli_entry("prosip-keys")
def _main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="prosip-keys", description=__doc__.splitlines()[0])
    add_version_argument(parser)
    parser.add_argument("name", nargs="+", help="key pair name(s), e.g. 'server' and one per client")
    parser.add_argument("-d", "--dir", type=Path, default=Path("keys"), help="output folder (default: keys/)")
    args = parser.parse_args(argv)
    for name in args.name:
        public, secret = make_keypair(args.dir, name)
        print(f"{name}: public {public}  secret {secret}")
    print("Copy the clients' .key files into an authorised-keys folder and start the daemon with "
          "prosipd --curve-secret-key SERVER.key_secret --curve-clients DIR (or publisher.curve_secret_key and "
          "publisher.curve_clients in its config file); without a client folder any client that knows the "
          "server's public key is let in.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
