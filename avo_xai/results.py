"""Result folders: every run writes a manifest (command, versions, checkpoint hashes,
parameters, seeds) beside its tables, arrays and figures, so that later commands can re-plot,
compare or assemble it without recomputing."""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

from avo_xai import __version__
from avo_xai._hardware import cpu_has_native_bf16, cpu_name
from avo_xai.errors import ResultError

MANIFEST = "manifest.json"
PACKAGES = ("torch", "captum", "numpy", "pandas", "opencv-python-headless", "matplotlib", "onnxruntime",
            "onnx", "jinja2", "click")


def package_versions() -> dict[str, str]:
    out = {"avo-xai": __version__, "python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def machine_info() -> dict:
    """What the timings in a result depend on: CPU model, cores, OS, and whether the CPU has
    hardware bfloat16 (``avo-xai train --precision bf16`` pays off only there)."""
    info = {"cpu": cpu_name(), "cores": os.cpu_count(), "platform": platform.platform()}
    if "torch" in sys.modules:  # never import torch just for this
        info["hardware_bf16"] = cpu_has_native_bf16()
    return info


def build_manifest(kind: str, parameters: dict, checkpoints: dict[str, dict] | None = None,
                   data: dict | None = None, extra: dict | None = None) -> dict:
    """The manifest of a result folder of ``kind`` (saliency, loss, consistency, evaluate, ...)."""
    return {
        "kind": kind,
        "command": " ".join(["avo-xai"] + sys.argv[1:]) if sys.argv and "avo-xai" in sys.argv[0] else " ".join(sys.argv),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "versions": package_versions(),
        "machine": machine_info(),
        "parameters": parameters,
        "checkpoints": checkpoints or {},
        "data": data or {},
        **(extra or {}),
    }


def write_manifest(folder: Path, manifest: dict) -> Path:
    path = Path(folder) / MANIFEST
    path.write_text(json.dumps(manifest, indent=2, default=str))
    return path


def read_manifest(folder: str | Path, kinds: tuple[str, ...] | None = None) -> dict:
    """The manifest of a result folder; a folder without one is not a result folder."""
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.is_file():
        raise ResultError(f"{folder} is not an avo-xai result folder (no {MANIFEST}); give the --out "
                          "folder of a saliency, loss, consistency or evaluate run")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ResultError(f"{path} is not valid JSON ({err.msg}, line {err.lineno}); rerun the command "
                          "that wrote it") from None
    except (UnicodeDecodeError, RecursionError) as err:
        raise ResultError(f"{path} is not a readable manifest ({type(err).__name__}); rerun the command that "
                          "wrote it") from None
    if not isinstance(manifest, dict):
        raise ResultError(f"{path} holds a JSON {type(manifest).__name__}, not the object of an avo-xai "
                          "manifest; rerun the command that wrote it")
    if kinds and manifest.get("kind") not in kinds:
        raise ResultError(f"{folder} holds a {manifest.get('kind')!r} result, not one of {', '.join(kinds)}")
    return manifest


def result_kind(folder: str | Path) -> str | None:
    """The kind of the avo-xai result in ``folder``, or None when it is not one (no manifest, a
    manifest that does not parse, or one avo-xai did not write: it names a kind and the avo-xai
    version). Never raises for a bad folder: callers use it to decide whether a folder may be
    replaced."""
    try:
        manifest = json.loads((Path(folder) / MANIFEST).read_text())
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("versions"), dict):
        return None
    kind = manifest.get("kind")
    return kind if isinstance(kind, str) and kind and "avo-xai" in manifest["versions"] else None


# -- result kinds ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class ResultKind:
    """What an analysis writes and how its folder reads, declared once beside the analysis.

    ``sections(folder, layout)`` builds the report sections and ``figures(folder)`` the
    (name, matplotlib figure) pairs of a :class:`~avo_xai.report.folder.ResultFolder`, from its
    files alone, so that the analysis's own report, ``avo-xai report --from`` and the PNG sheets
    show the same; ``tables`` names the CSV files the report reads with their required and
    numeric columns (a damaged table is one line naming it); ``title`` the page title of its
    own report; ``figure_files``: the figures are also files of the folder (at ``figure_dpi``)."""

    name: str
    sections: Callable
    figures: Callable | None = None
    tables: Mapping[str, tuple[tuple[str, ...], tuple[str, ...]]] = field(default_factory=dict)
    title: Callable[[dict], str] | None = None
    figure_dpi: int = 150
    figure_files: bool = True  # the writer saves the figures as PNG files beside the report


_KINDS: dict[str, ResultKind] = {}


def register_kind(kind: ResultKind) -> ResultKind:
    """Add (or replace, by name) a result kind; returns it, so an analysis keeps it as a constant."""
    _KINDS[kind.name] = kind
    return kind


def registered_kinds() -> dict[str, ResultKind]:
    return dict(_KINDS)


def kind_named(name: str, folder: str | Path = "") -> ResultKind:
    """The registered kind ``name``, else a one-line :class:`ResultError`."""
    if name not in _KINDS:
        known = ", ".join(sorted(_KINDS)) or "none registered (import avo_xai.analyses)"
        where = f"{folder} holds a {name!r} result, " if folder else f"{name!r} is "
        raise ResultError(f"{where}not a kind a report is made of (kinds: {known})")
    return _KINDS[name]


def checkpoint_record(ckpt) -> dict:
    """What a manifest says about a model: file, sha256, architecture, configuration, training."""
    prov = ckpt.provenance or {}
    config = getattr(getattr(ckpt, "config", None), "name", None) or getattr(ckpt, "config_name", None)
    return {"path": str(ckpt.path), "sha256": ckpt.sha256, "arch": ckpt.arch, "config": config,
            "kind": getattr(ckpt, "kind", "avo-xai"),
            "input_size": list(ckpt.input_size), "trained_on": prov.get("data"),
            "train_seqs": prov.get("train_seqs"), "epochs": prov.get("epochs")}
