"""The ``avo-xai train`` command that reproduces a run, rebuilt from the settings it stored.

A checkpoint keeps every knob of its run (``TrainSettings.to_dict``); the zoo's cards show the
command of every round that made a model, with every setting spelled out (defaults included),
so that a card says exactly how to train the model again.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

# settings key -> the option that sets it, in the order ``avo-xai train --help`` lists them
_VALUE_OPTIONS = (
    ("train_seqs", "--train-seqs"), ("camera", "--camera"), ("epochs", "--epochs"),
    ("batch_size", "--batch-size"), ("min_len", "--min-len"), ("max_len", "--max-len"),
    ("len_warmup", "--len-warmup"), ("lr", "--lr"), ("threads", "--threads"), ("patience", "--patience"),
    ("flip", "--flip"), ("gray", "--gray"), ("photometric", "--photometric"), ("skip", "--skip"),
    ("static_pairs", "--static-pairs"), ("reversed_pairs", "--reversed-pairs"),
    ("black_pairs", "--black-pairs"), ("static_views", "--static-views"), ("drop_frames", "--drop-frames"),
    ("precision", "--precision"), ("ema", "--ema"), ("loss_weighting", "--loss-weighting"),
    ("weight_warmup", "--weight-warmup"), ("seed", "--seed"),
)
# a built-in world's cache folder: v<generator>-seed<seed>[-traffic<k>]-<h>x<w> (data.builtin)
_BUILTIN_DIR = re.compile(r"v\d+-seed(\d+)(?:-traffic([0-9.]+))?-\d+x\d+")


def _value(v) -> str:
    if isinstance(v, (list, tuple)):
        return ",".join(str(x) for x in v)
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def _builtin_world(root: str) -> str | None:
    """``SEED`` or ``SEEDxK`` for a built-in world's cache folder; None for any other folder."""
    match = _BUILTIN_DIR.fullmatch(Path(root).name)
    if match is None or Path(root).parent.name != "builtin":
        return None
    seed, traffic = match.groups()
    return seed if traffic is None else f"{seed}x{traffic}"


def _defaults() -> dict:
    from dataclasses import MISSING, fields

    from avo_xai.training.trainer import TrainSettings

    return {f.name: f.default for f in fields(TrainSettings) if f.default is not MISSING}


def training_command(settings: dict, out: str | None = None) -> str:
    """The ``avo-xai train`` command line of a run with these stored settings."""
    from avo_xai.models.vonet.config import get_config

    settings = {**_defaults(), **settings}  # a setting older checkpoints lack had its default then
    config = settings["config"]
    args = ["avo-xai", "train", "--model", settings["arch"], "--config", config["name"]]
    try:
        named = get_config(config["name"]).to_dict()
    except Exception:  # a configuration this version does not know: its size is all we can say
        named = {}
    if list(config.get("input_size") or []) != list(named.get("input_size") or []):
        args += ["--input-size", "x".join(str(v) for v in config["input_size"])]
    main_world = _builtin_world(settings["data_root"])
    if main_world is None:
        args += ["--kitti-root", settings["data_root"]]
    extra = settings.get("extra_roots") or []
    if extra:
        worlds = [_builtin_world(r) for r in extra]
        args += ["--extra-seeds", ",".join(w if w is not None else str(r) for w, r in zip(worlds, extra))]
    for key, option in _VALUE_OPTIONS:
        if settings.get(key) is not None:
            args += [option, _value(settings[key])]
    if settings.get("lr_decay"):
        args.append("--lr-decay")
    if settings.get("init"):
        args += ["--init", settings["init"]]
    if out is not None:
        args += ["--out", out]
    return shlex.join(args)


def training_commands(provenance: dict, out: str) -> list[str]:
    """The ``avo-xai train`` command of every round that made a checkpoint (its provenance),
    first to last; a round's output is the next round's ``--init``, the last one's is ``out``."""
    from avo_xai.models.vonet.zoo import training_stages

    stages = [st for st in training_stages(provenance) if st["settings"]]
    outs = [nxt["settings"].get("init") for nxt in stages[1:]] + [out]
    return [training_command(st["settings"], o) for st, o in zip(stages, outs)]
