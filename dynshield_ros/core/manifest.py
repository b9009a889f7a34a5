"""Policy folders carry their own integrity (DESIGN §7): `manifest.json` holds the SHA-256 of each
policy file and of the training config beside it, and every loader verifies the file it reads.

A folder with a manifest refuses a file whose hash differs, or one the manifest does not list;
a folder without one (written before manifests existed) is read unverified, and the loader says so.
"""
from __future__ import annotations

import hashlib
import json
import os

MANIFEST = "manifest.json"
LISTED = ("task.pt", "supervisor.pt", "config.json")
"""The files a manifest covers, where they exist: the policies and the config they were trained with."""


class PolicyFileError(ValueError):
    """A policy file that must not be used; the message is one line naming the file and the fault."""


def sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def config_sha256(config_json: str) -> str:
    """SHA-256 of the training config (the `config` entry of config.json, as canonical JSON)."""
    with open(config_json, encoding="utf-8") as f:
        cfg = json.load(f).get("config", {})
    return hashlib.sha256(json.dumps(cfg, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def write_manifest(folder: str) -> str:
    """Hash the listed files present in `folder` into <folder>/manifest.json (atomically)."""
    files = {n: sha256(os.path.join(folder, n)) for n in LISTED if os.path.isfile(os.path.join(folder, n))}
    data = {"format": "dynshield_manifest", "version": 1, "sha256": files}
    cfg = os.path.join(folder, "config.json")
    if os.path.isfile(cfg):
        data["config_sha256"] = config_sha256(cfg)
    path = os.path.join(folder, MANIFEST)
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=1, sort_keys=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def verify(path: str) -> bool:
    """True when `path` matches its folder's manifest, False when the folder has none; raises
    PolicyFileError for a file that differs from the manifest or is not listed in it."""
    folder = os.path.dirname(os.path.abspath(path))
    mpath = os.path.join(folder, MANIFEST)
    if not os.path.exists(mpath):
        return False
    try:
        with open(mpath, encoding="utf-8") as f:
            listed = json.load(f)["sha256"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise PolicyFileError(f"{mpath}: not a readable manifest ({type(exc).__name__}); "
                              f"expected {{\"sha256\": {{file: hex digest}}}}") from None
    name = os.path.basename(path)
    if name not in listed:
        raise PolicyFileError(f"{path}: not listed in {mpath}; expected one of {sorted(listed)}")
    if not os.path.isfile(path):
        raise PolicyFileError(f"{path}: no such file (listed in {mpath})")
    got = sha256(path)
    if got != listed[name]:
        raise PolicyFileError(f"{path}: damaged: SHA-256 {got[:12]}… differs from the manifest's "
                              f"{str(listed[name])[:12]}… ({os.path.getsize(path)} bytes); refusing to load it")
    return True


def supervised(folder: str) -> bool:
    """Whether a policy folder runs with a supervisor agent. False only for a folder that shows it
    has none: its config.json records a method trained without one (`mpc_tuned`, `sac*`), and
    there is neither a supervisor.pt nor a manifest entry for one. Anything else counts as
    supervised (supervisor.pt there or listed; no config, one that cannot be read, or one that names
    a method with a supervisor or an unknown one; a manifest that cannot be read; no folder), so
    that supervisor_node refuses by name whatever is missing, rather than the robot quietly running
    behind another shield."""
    from .pipeline import METHOD_SPEC  # noqa: PLC0415

    if os.path.exists(os.path.join(folder, "supervisor.pt")):
        return True
    try:
        with open(os.path.join(folder, "config.json"), encoding="utf-8") as f:
            method = json.load(f)["method"]
        listed: dict = {}
        if os.path.exists(os.path.join(folder, MANIFEST)):
            with open(os.path.join(folder, MANIFEST), encoding="utf-8") as f:
                listed = json.load(f)["sha256"]
        return "supervisor.pt" in listed or method not in METHOD_SPEC or METHOD_SPEC[method][1]
    except (OSError, ValueError, KeyError, TypeError):
        return True
