"""Checkpoints: a plain ``state_dict`` file (``NAME.pt``) plus JSON metadata beside it (``NAME.json``).

The metadata holds the architecture config, voxel size, label codes, a training summary and the
sha256 of the ``.pt`` file. Loading verifies the hash before reading the weights with
``torch.load(weights_only=True)`` (no pickled code runs), rebuilds the network from the config,
and refuses anything that does not match with :class:`~chamelion_cli.errors.CheckpointError`.
Both files are written atomically (temp file in the same folder, then ``os.replace``).
"""

from __future__ import annotations

import datetime
import hashlib
import io
import json
import pickle
import warnings
from pathlib import Path
from typing import Any

import torch

from chamelion_cli.errors import CheckpointError
from chamelion_cli.io.atomic import atomic_write_bytes
from chamelion_cli.model.network import ChangeNet, ChangeNetConfig
from chamelion_cli.types import Label

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "load_checkpoint",
    "metadata_path",
    "read_metadata",
    "save_checkpoint",
    "update_training_metadata",
]

FORMAT = "chamelion-changenet"
FORMAT_VERSION = 1
CLASSES = ["static", "positive", "negative"]


def metadata_path(path: str | Path) -> Path:
    """The JSON metadata file that belongs to weights file ``path``."""
    return Path(path).with_suffix(".json")


def _meta_bytes(meta: dict[str, Any]) -> bytes:
    try:
        return (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode()
    except TypeError as exc:
        raise CheckpointError(f"training summary is not JSON-serializable: {exc}") from exc


def save_checkpoint(
    path: str | Path,
    model: ChangeNet,
    training: dict[str, Any] | None = None,
) -> Path:
    """Write ``model``'s weights to ``path`` (``.pt``) and its metadata to ``path`` with ``.json``.

    ``training`` is a JSON-serializable summary (epochs, data, losses, ...). Returns the weights path.
    """
    path = Path(path)
    if path.suffix != ".pt":
        raise CheckpointError(f"checkpoint path must end in .pt: {path}")
    if not path.parent.is_dir():
        raise CheckpointError(f"checkpoint folder does not exist: {path.parent}")
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    buf = io.BytesIO()
    torch.save(state, buf)
    data = buf.getvalue()
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": model.config.to_dict(),
        "fused": bool(model.is_fused),
        "voxel_size": model.config.voxel_size,
        "classes": CLASSES,
        "label_codes": {
            "static": int(Label.STATIC),
            "positive": int(Label.POSITIVE),
            "negative": int(Label.NEGATIVE),
        },
        "num_parameters": model.num_parameters(),
        "training": training or {},
        "weights_file": path.name,
        "weights_sha256": hashlib.sha256(data).hexdigest(),
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "torch_version": torch.__version__,
    }
    meta_bytes = _meta_bytes(meta)
    atomic_write_bytes(path, data, fsync=True)
    atomic_write_bytes(metadata_path(path), meta_bytes, fsync=True)
    return path


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The checked metadata of checkpoint ``path`` (raises CheckpointError)."""
    mpath = metadata_path(path)
    try:
        meta = json.loads(mpath.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint metadata not found: {mpath}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"unreadable checkpoint metadata {mpath}: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{mpath} is not a {FORMAT} checkpoint")
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{mpath}: unsupported format version {meta.get('format_version')!r}")
    for key in ("config", "weights_sha256", "label_codes"):
        if key not in meta:
            raise CheckpointError(f"{mpath}: metadata lacks {key!r}")
    expected = {"static": int(Label.STATIC), "positive": int(Label.POSITIVE), "negative": int(Label.NEGATIVE)}
    if meta["label_codes"] != expected:
        raise CheckpointError(f"{mpath}: label codes {meta['label_codes']} differ from {expected}")
    return meta


def update_training_metadata(path: str | Path, entries: dict[str, Any]) -> dict[str, Any]:
    """Set ``entries`` in the ``training`` summary of checkpoint ``path``'s metadata; return the metadata.

    The weights file is not touched (its sha256 stays valid): this is how values chosen after
    training, such as the recommended thresholds of ``chamelion tune --apply``, are recorded.
    The JSON is replaced atomically.
    """
    meta = read_metadata(path)
    training = dict(meta.get("training") or {})
    training.update(entries)
    meta["training"] = training
    atomic_write_bytes(metadata_path(path), _meta_bytes(meta), fsync=True)
    return meta


def _unpickler_reason(exc: Exception) -> str:
    """The line of torch's weights-only refusal that names what was refused.

    The rest of torch's message (several paragraphs) is advice about ``weights_only=False``,
    which is exactly what must not be done with an untrusted file.
    """
    advice = ("Weights only load failed", "Please file an issue", "Check the documentation")
    for line in str(exc).splitlines():
        line = line.strip()
        if line and not line.startswith(advice):
            return line.rstrip(".")
    return "not a plain state_dict"


def load_checkpoint(
    path: str | Path, map_location: str | torch.device = "cpu"
) -> tuple[ChangeNet, dict[str, Any]]:
    """Load a checkpoint written by :func:`save_checkpoint`: the network (eval mode) and its metadata."""
    path = Path(path)
    meta = read_metadata(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"cannot read checkpoint weights {path}: {exc.strerror or exc}") from None
    digest = hashlib.sha256(data).hexdigest()
    if digest != meta["weights_sha256"]:
        raise CheckpointError(
            f"checkpoint {path} does not match its metadata (sha256 {digest[:12]}…, expected "
            f"{str(meta['weights_sha256'])[:12]}…): corrupted or replaced"
        )
    try:
        config = ChangeNetConfig.from_dict(meta["config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {path}: bad architecture config: {exc}") from None
    try:
        with warnings.catch_warnings():
            # torch warns about pickle protocols it may not support; the outcome is all that counts
            warnings.simplefilter("ignore")
            state = torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(
            f"checkpoint {path} refused: it is not a plain weights file, and loading it as a pickle "
            f"could run code ({_unpickler_reason(exc)})"
        ) from None
    except Exception as exc:  # torch raises several types for malformed files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"checkpoint {path} is not a readable weights file: {first}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} does not hold a state_dict")
    model = ChangeNet(config)
    if meta.get("fused"):
        model = model.fused()
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise CheckpointError(f"checkpoint {path} does not fit its architecture config: {first}") from None
    return model.to(map_location).eval(), meta
