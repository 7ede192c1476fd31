"""OBU keys: provisioning, the RSU's key store, and one key file per OBU.

    python -m services.rsu_gateway.keys provision --obu ID [--obu ID ...] --store DIR
                                                  [--rsu-id ID] [--force]
    python -m services.rsu_gateway.keys show --store DIR

Each OBU has its own random 32-byte key (the `secrets` module); the RSU holds all of them, each
OBU only its own, so a stolen OBU exposes one vehicle's link and no other. Layout of a store:

    DIR/            0700
      rsu.keys      0600  JSON: rsu_id and every OBU's key id and key (hex)
      obu/          0700
        <ID>.key    0600  JSON: the one OBU's id, key id, key (hex) and the RSU id it talks to

Provisioning adds OBUs to an existing store; it refuses to replace an OBU's key unless told to
(--force), and a replaced key gets the next key id, so a vehicle still holding the old file is
rejected as unknown_key instead of failing every tag. The loaders refuse a file that group or
others may read or write, as ssh does with private keys: a key that others could read must be
assumed known to them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import secrets
import stat
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

from services.rsu_gateway.protocol import check_obu_id

__all__ = ["KEY_BYTES", "KeyStore", "KeyStoreError", "ObuKey", "load_obu_key", "load_store",
           "main", "obu_key_path", "provision", "store_path"]

KEY_BYTES = 32
STORE_FILE = "rsu.keys"
OBU_DIR = "obu"
FORMAT_VERSION = 1


class KeyStoreError(Exception):
    """A key store or key file that cannot be used, with a message saying what to do."""


@dataclasses.dataclass(frozen=True)
class ObuKey:
    obu_id: str
    key_id: int
    key: bytes = dataclasses.field(repr=False)  # never in a log line
    rsu_id: str


@dataclasses.dataclass(frozen=True)
class KeyStore:
    """The RSU's side: its own id and the current key of every provisioned OBU."""

    rsu_id: str
    keys: dict[str, ObuKey]


def store_path(store_dir: Path) -> Path:
    return Path(store_dir) / STORE_FILE


def obu_key_path(store_dir: Path, obu_id: str) -> Path:
    return Path(store_dir) / OBU_DIR / f"{check_obu_id(obu_id)}.key"


# ---------------------------------------------------------------------------------------------
# Reading


def _read_private(path: Path) -> dict:
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except FileNotFoundError:
        raise KeyStoreError(f"key file {path} does not exist") from None
    except OSError as e:
        raise KeyStoreError(f"cannot open key file {path}: {e.strerror}") from None
    with os.fdopen(fd, "rb") as f:
        # fstat of the open file, not stat of the path: the file checked is the file read
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise KeyStoreError(f"key file {path} is not a regular file")
        mode = stat.S_IMODE(st.st_mode)
        if mode & 0o077:
            raise KeyStoreError(
                f"key file {path} is accessible by group or others (mode {mode:04o}); a key "
                f"others can read is no secret. Restrict it with: chmod 600 {path} (and "
                f"re-provision if it may have been read)")
        raw = f.read()
    try:
        data = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise KeyStoreError(f"key file {path} is not valid JSON: {e}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT_VERSION:
        raise KeyStoreError(f"key file {path} is not a rampguide key file (format "
                            f"{FORMAT_VERSION})")
    return data


def _key_entry(obu_id: str, entry: object, rsu_id: str, path: Path) -> ObuKey:
    try:
        if not isinstance(entry, dict):
            raise TypeError
        key = bytes.fromhex(entry["key"])
        key_id = entry["key_id"]
        if len(key) != KEY_BYTES or not isinstance(key_id, int) or not 0 <= key_id < 2**32:
            raise ValueError
        return ObuKey(obu_id=check_obu_id(obu_id), key_id=key_id, key=key, rsu_id=rsu_id)
    except (KeyError, TypeError, ValueError):
        raise KeyStoreError(f"key file {path}: invalid entry for OBU {obu_id!r}") from None


def load_store(store_dir: Path) -> KeyStore:
    """The RSU key store of a provisioned directory."""
    path = store_path(store_dir)
    data = _read_private(path)
    try:
        rsu_id = check_obu_id(data["rsu_id"])
        entries = data["keys"]
        if not isinstance(entries, dict):
            raise ValueError
    except (KeyError, ValueError, TypeError):
        raise KeyStoreError(f"key store {path} has no valid rsu_id and keys") from None
    return KeyStore(rsu_id=rsu_id, keys={oid: _key_entry(oid, e, rsu_id, path)
                                         for oid, e in entries.items()})


def load_obu_key(path: Path) -> ObuKey:
    """One OBU's key file."""
    data = _read_private(path)
    try:
        obu_id = data["obu_id"]
        rsu_id = check_obu_id(data["rsu_id"])
    except (KeyError, ValueError):
        raise KeyStoreError(f"key file {path} has no valid obu_id and rsu_id") from None
    return _key_entry(obu_id, data, rsu_id, Path(path))


# ---------------------------------------------------------------------------------------------
# Writing


def _private_dir(path: Path) -> None:
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    # mkdir's mode is filtered by the umask, and an existing directory keeps its own: set it
    os.chmod(path, 0o700)


def _write_private(path: Path, data: dict, replace: bool) -> None:
    """Write JSON to path with mode 0600, atomically: a crash leaves the old file or the new
    one, never half a key. Without replace, an existing file is an error (checked again here,
    atomically, in case one appeared since the caller looked)."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    try:
        with os.fdopen(fd, "w") as f:
            os.fchmod(f.fileno(), 0o600)  # the umask may have taken bits off; never added
            json.dump(data, f, indent=1, sort_keys=True)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        if replace:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)  # fails if path exists: no silent overwrite
            except FileExistsError:
                raise KeyStoreError(f"{path} exists; use --force to replace it") from None
    finally:
        tmp.unlink(missing_ok=True)


def provision(store_dir: Path, obu_ids: Iterable[str], rsu_id: str = "rsu1",
              force: bool = False) -> list[Path]:
    """Generate a key for each OBU, add them to the RSU store in store_dir (created if needed)
    and write one key file per OBU. Without force, nothing is written if any of the OBUs
    already has a key. Returns the files written."""
    store_dir = Path(store_dir)
    ids = list(dict.fromkeys(obu_ids))  # order kept, duplicates dropped
    if not ids:
        raise KeyStoreError("no OBU ids given")
    for oid in ids:
        try:
            check_obu_id(oid)
        except ValueError as e:
            raise KeyStoreError(str(e)) from None
    try:
        check_obu_id(rsu_id)
    except ValueError as e:
        raise KeyStoreError(f"rsu id: {e}") from None

    existing: dict[str, dict] = {}
    spath = store_path(store_dir)
    if spath.exists():
        data = _read_private(spath)
        if data.get("rsu_id") != rsu_id:
            raise KeyStoreError(f"{spath} belongs to RSU {data.get('rsu_id')!r}, not "
                                f"{rsu_id!r}")
        existing = dict(data.get("keys", {}))
    clash = [oid for oid in ids if oid in existing or obu_key_path(store_dir, oid).exists()]
    if clash and not force:
        raise KeyStoreError(f"OBU(s) {', '.join(clash)} already have keys in {store_dir}; use "
                            "--force to replace them (their old key files stop working)")

    _private_dir(store_dir)
    _private_dir(store_dir / OBU_DIR)
    written: list[Path] = []
    new_entries = dict(existing)
    per_obu: list[tuple[Path, dict]] = []
    for oid in ids:
        old = existing.get(oid)
        old_id = old.get("key_id", 0) if isinstance(old, dict) else 0
        key_id = old_id + 1 if isinstance(old_id, int) and 0 <= old_id < 2**32 - 1 else 1
        entry = {"key_id": key_id, "key": secrets.token_bytes(KEY_BYTES).hex()}
        new_entries[oid] = entry
        per_obu.append((obu_key_path(store_dir, oid),
                        {"format": FORMAT_VERSION, "obu_id": oid, "rsu_id": rsu_id, **entry}))
    # the RSU store first: an OBU file without its key in the store would be useless, a store
    # entry without its OBU file is only a vehicle that cannot connect yet
    _write_private(spath, {"format": FORMAT_VERSION, "rsu_id": rsu_id, "keys": new_entries},
                   replace=True)
    written.append(spath)
    for path, data in per_obu:
        _write_private(path, data, replace=force)
        written.append(path)
    return written


# ---------------------------------------------------------------------------------------------
# Command line


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["bus"]:  # the bus's certificates across hosts: rampguide/bustls.py
        from rampguide import bustls

        return bustls.main(argv[1:])
    ap = argparse.ArgumentParser(prog="rampguide keys",
                                 description="OBU keys of the RSU radio (also: python -m "
                                             "services.rsu_gateway.keys); `keys bus`: the "
                                             "bus's TLS certificates and access control")
    sub = ap.add_subparsers(dest="command", required=True)
    prov = sub.add_parser("provision", help="generate keys for OBUs")
    prov.add_argument("--obu", action="append", required=True, metavar="ID",
                      help="an OBU id (repeatable)")
    prov.add_argument("--store", type=Path, required=True, metavar="DIR",
                      help="the key store directory")
    prov.add_argument("--rsu-id", default="rsu1", help="the RSU's id (default rsu1)")
    prov.add_argument("--force", action="store_true", help="replace existing keys")
    show = sub.add_parser("show", help="list the OBUs of a store (ids and key ids, no keys)")
    show.add_argument("--store", type=Path, required=True, metavar="DIR")
    args = ap.parse_args(argv)
    try:
        if args.command == "provision":
            for path in provision(args.store, args.obu, args.rsu_id, args.force):
                print(f"wrote {path}")
            print("give each vehicle its own obu/<ID>.key; the RSU reads rsu.keys")
        else:
            store = load_store(args.store)
            print(f"RSU {store.rsu_id}: {len(store.keys)} OBU(s)")
            for oid, k in sorted(store.keys.items()):
                print(f"  {oid}  key id {k.key_id}")
    except KeyStoreError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
