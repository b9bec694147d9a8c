"""Provenance written into an exported model's ONNX metadata (plain strings).

Keys (besides ``superfusion.config``, ``superfusion.inputs`` / ``superfusion.outputs``
that ``export_onnx`` writes itself):

- ``superfusion.version``: the installed package version;
- ``superfusion.git_commit``: ``git rev-parse HEAD`` of the source tree ("unknown"
  outside a git checkout), with a ``-dirty`` suffix when tracked files differ from it;
- ``superfusion.training_data``: JSON describing what the weights were trained on
  (the checkpoint's training settings, epoch / step, best validation IoU, and any
  dataset fields it records), or a sentence such as "none (random weights)";
- ``superfusion.exported_at``: UTC time of the export, ISO 8601;
- ``superfusion.quantization``: only on quantised models (see ``export.quantize``);
- ``superfusion.weight_storage``: only on models whose weights are stored in float16
  (``export.quantize.half_weights``; float32 arithmetic, not quantised).

No torch here: the checkpoint is passed in already loaded (a dict).
"""
from __future__ import annotations

import datetime as _dt
import json
import subprocess
from pathlib import Path

PREFIX = "superfusion."
KEYS = ("superfusion.version", "superfusion.git_commit", "superfusion.training_data", "superfusion.exported_at")
#: checkpoint fields copied into the training-data record when present
_CHECKPOINT_FIELDS = ("epoch", "step", "step_in_epoch", "best", "dataroot", "version", "train_scenes",
                      "val_scenes", "train_tokens", "scenes", "dataset")


def package_version() -> str:
    """The installed ``superfusion`` distribution's version ("unknown" when not installed)."""
    from importlib import metadata

    try:
        return metadata.version("superfusion")
    except metadata.PackageNotFoundError:
        return "unknown"


def git_commit(repo: str | Path | None = None) -> str:
    """``git rev-parse HEAD`` of ``repo`` (default: this source tree), "-dirty" appended
    when tracked files have uncommitted changes; "unknown" without git or a checkout."""
    repo = Path(repo) if repo is not None else Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=10)
        if head.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
        return head.stdout.strip() + ("-dirty" if dirty.returncode == 0 and dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def training_data(checkpoint: dict | None, path: str | Path | None = None) -> str:
    """A JSON string describing a checkpoint's training (or "none (random weights)").

    Records the checkpoint path, the fields of ``_CHECKPOINT_FIELDS`` it has, the
    training settings (``train_config``), any ``training_data`` dict it carries and the
    model config's ``extra`` (where ``superfusion train`` puts dataroot, version and
    sample counts)."""
    if checkpoint is None:
        return "none (random weights)"
    rec: dict = {}
    if path is not None:
        rec["checkpoint"] = str(path)
    for k in _CHECKPOINT_FIELDS:
        if k in checkpoint:
            rec[k] = checkpoint[k]
    if isinstance(checkpoint.get("training_data"), dict):
        rec.update(checkpoint["training_data"])
    try:  # `superfusion train` records the dataset in the model config's ``extra``
        extra = json.loads(checkpoint.get("config", "{}")).get("extra", {})
    except (TypeError, ValueError, AttributeError):
        extra = {}
    if isinstance(extra, dict):
        rec.update(extra)
    tc = checkpoint.get("train_config")
    if isinstance(tc, dict):
        keep = ("epochs", "batch_size", "lr", "schedule", "seed", "max_steps", "augment")
        rec["train_config"] = {k: tc[k] for k in keep if k in tc}
    return json.dumps(rec, sort_keys=True, default=str)


def export_metadata(checkpoint: dict | None = None, checkpoint_path: str | Path | None = None,
                    extra: dict[str, str] | None = None) -> dict[str, str]:
    """The provenance keys (``KEYS``) for ``export_onnx(..., metadata=...)``, plus ``extra``."""
    meta = {
        "superfusion.version": package_version(),
        "superfusion.git_commit": git_commit(),
        "superfusion.training_data": training_data(checkpoint, checkpoint_path),
        "superfusion.exported_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    meta.update({k: str(v) for k, v in (extra or {}).items()})
    return meta


def read_metadata(path: str | Path) -> dict[str, str]:
    """All metadata of an ONNX file (parsed with ``onnx``; no session is built)."""
    import onnx

    return {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
