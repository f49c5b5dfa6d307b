"""The shipped models, trained here with ``avo-xai train`` on the built-in training sequences.

A model is named by a zoo name (``avo``, ``deepvo``) or by a checkpoint path anywhere that takes
``--models``.
"""

from __future__ import annotations

from pathlib import Path

from avo_xai.errors import CheckpointError
from avo_xai.models.vonet.checkpoint import Checkpoint, load_checkpoint
from avo_xai.models.vonet.network import VONet

WEIGHTS_DIR = Path(__file__).parent / "weights"
ZOO: dict[str, str] = {"avo": "avo-small.pt", "deepvo": "deepvo-small.pt"}


def resolve(spec: str) -> Path:
    """A zoo name or a checkpoint path -> the checkpoint file."""
    if spec in ZOO:
        path = WEIGHTS_DIR / ZOO[spec]
        if not path.is_file():
            raise CheckpointError(f"the zoo model {spec!r} is not installed ({path} is missing); reinstall "
                                  "avo-xai or pass a checkpoint path to --models")
        return path
    path = Path(spec).expanduser()
    if path.is_dir():
        found = sorted(p.name for p in path.glob("*.pt") if p.is_file())
        shown = ", ".join(found[:5]) + (f", ... ({len(found)} in all)" if len(found) > 5 else "")
        inside = f" (it holds {shown})" if found else " (it holds no .pt files)"
        raise CheckpointError(f"{spec} is a folder, not a checkpoint{inside}; give a checkpoint file inside "
                              "it, e.g. the --out of `avo-xai train`")
    if not path.exists():
        raise CheckpointError(f"{spec!r} is neither a zoo model ({', '.join(ZOO)}) nor an existing checkpoint "
                              "file; `avo-xai zoo` lists the models")
    return path


def load(spec: str) -> tuple[VONet, Checkpoint]:
    """Build the model named by ``spec`` (zoo name or path), in eval mode."""
    ckpt = load_checkpoint(resolve(spec))
    return ckpt.build_model(), ckpt


def display_name(spec: str, ckpt: Checkpoint) -> str:
    """Short name for tables and figures: the zoo name, else arch and file stem."""
    return spec if spec in ZOO else f"{ckpt.arch}:{Path(spec).stem}"


def training_stages(provenance: dict) -> list[dict]:
    """The runs that made a checkpoint, first to last (a fine-tune records its start in ``init``)."""
    stages, node = [], provenance
    while node:
        stages.append({"epochs": node.get("epochs"), "seconds": node.get("training_seconds") or 0.0,
                       "settings": node.get("settings")})
        node = node.get("init")
    return stages[::-1]


def _paper_val_loss(prov: dict) -> float | None:
    """The paper's validation loss at the kept epoch (a run on learned weights selects by its own)."""
    best = prov.get("best_epoch")
    for h in prov.get("history") or []:
        if h.get("epoch") == best:
            return h.get("val_paper_loss", h.get("val_loss"))
    return prov.get("val_loss")


CARDS_FILE = WEIGHTS_DIR / "cards.json"


def write_cards(extra: dict[str, dict] | None = None) -> Path:
    """Write ``weights/cards.json``: the rows of :func:`entries` with ``extra`` per model (the
    input-dependence summary and the training commands ``benchmarks/zoo_cards.py`` adds), which ``avo-xai zoo`` lists
    without loading torch. Run it whenever the shipped weights change; the listing checks each
    file's sha256 against it."""
    import json

    from avo_xai._fs import atomic_file

    rows = entries()
    for r in rows:
        r["file"] = Path(r["file"]).name  # beside the cards, wherever the package is installed
        r.update((extra or {}).get(r["name"], {}))
    with atomic_file(CARDS_FILE) as fh:
        fh.write(json.dumps({"cards": rows}, indent=1, default=float) + "\n")
    return CARDS_FILE


def entries() -> list[dict]:
    """One row per shipped model: name, architecture, configuration, data, metrics, sha256."""
    rows = []
    for name in ZOO:
        path = WEIGHTS_DIR / ZOO[name]
        if not path.is_file():
            rows.append({"name": name, "file": str(path), "installed": False})
            continue
        ckpt = load_checkpoint(path)
        prov = ckpt.provenance
        stages = training_stages(prov)
        rows.append({
            "name": name, "file": str(path), "installed": True, "arch": ckpt.arch, "config": ckpt.config.name,
            "input_size": "x".join(map(str, ckpt.input_size)),
            "parameters": sum(p.numel() for p in ckpt.build_model().parameters()),
            "training_data": prov.get("data"), "train_seqs": prov.get("train_seqs"),
            "epochs": "+".join(str(st["epochs"]) for st in stages),
            "val_loss": prov.get("val_loss"),
            "loss_weighting": (prov.get("settings") or {}).get("loss_weighting", "paper"),
            "val_paper_loss": _paper_val_loss(prov),
            "training_minutes": round(sum(st["seconds"] for st in stages) / 60.0, 1),
            "training_minutes_per_round": [round(st["seconds"] / 60.0, 1) for st in stages],
            "metrics": prov.get("metrics", {}), "sha256": ckpt.sha256,
            "size_mb": round(path.stat().st_size / 1e6, 2),
        })
    return rows
