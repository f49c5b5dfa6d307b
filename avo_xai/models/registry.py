"""Model families: one registry of the ways ``--models`` names a network.

A family is a prefix (``deepvo-pytorch:``, ``python:``; none for avo-xai's own checkpoints and
zoo names), a loader that gives a :class:`~avo_xai.models.protocol.VOModel` and what results
record of it (a checkpoint or a :class:`~avo_xai.models.protocol.ModelCard`), the files a
spec names (which ``--out`` must keep apart from) and a short display name. Each family
registers itself at the end of its own module; the built-in ones are listed in
:data:`BUILTIN_FAMILIES` and imported on first use. A user adds one with
:func:`register_family`, as a test does.
"""

from __future__ import annotations

import hashlib
import importlib
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from avo_xai.errors import CheckpointError
from avo_xai.models.contract import check_input_size
from avo_xai.models.protocol import VOModel

#: the modules of the built-in families (each calls :func:`register_family` when imported)
BUILTIN_FAMILIES = ("avo_xai.models.vonet.family", "avo_xai.models.deepvo_pytorch", "avo_xai.models.user_module",
                    "avo_xai.models.families")  # the package imports each of its modules

#: a model's name names its files and folders in a result: longer stems are shortened (with a
#: hash of the full one, so that two long names stay apart) to keep every file name legal
MAX_STEM = 64


@dataclass(frozen=True)
class ModelFamily:
    """How one kind of model is named, loaded and recorded.

    ``load(spec) -> (model, card)``: the model in eval mode on the CPU and its record (one-line
    :class:`CheckpointError` for a bad file); ``files(spec)``: the files the spec names, without
    loading them (unparseable specs give none: the loader reports them); ``name(spec, card)``:
    the display name (before shortening). ``prefix`` None marks the default family, which takes
    every spec no other prefix claims."""

    name: str
    prefix: str | None
    load: Callable[[str], tuple[VOModel, object]]
    files: Callable[[str], list[Path]]
    display: Callable[[str, object], str]
    help: str = ""
    conventions: dict = field(default_factory=dict)  # what the family's adapter implements, for cards


_FAMILIES: dict[str, ModelFamily] = {}
_loaded = False


def register_family(family: ModelFamily) -> ModelFamily:
    """Add (or replace, by name) a family; returns it, so a module can keep it as a constant."""
    if family.prefix is not None and not family.prefix.endswith(":"):
        raise ValueError(f"a family prefix ends with ':' (got {family.prefix!r})")
    _FAMILIES[family.name] = family
    return family


def parse_path_spec(spec: str, prefix: str, default: tuple[int, int], noun: str) -> tuple[Path, tuple[int, int]]:
    """``PREFIX:PATH[:HxW]`` -> (path, (H, W)); ``noun`` names PATH in messages (DIR, FILE). A
    trailing ``:HxW`` is the size (so a Windows drive letter stays part of the path)."""
    body = spec.removeprefix(prefix)
    path, sep, tail = body.rpartition(":")
    size = default
    example = f"{default[0]}x{default[1]}"
    if sep and re.fullmatch(r"-?\d+[xX]-?\d+", tail):
        h, w = (int(v) for v in re.split("[xX]", tail))
        if h < 1 or w < 1:
            raise CheckpointError(f"--models {spec}: the input size {tail} must be positive; give HxW, e.g. {example}")
        size = check_input_size((h, w), f"--models {spec}")
    elif sep and re.fullmatch(r"[-\dxX]+", tail):
        raise CheckpointError(f"--models {spec}: {tail!r} is not an input size; give {prefix}{noun}:HxW, "
                              f"e.g. :{example}")
    else:
        path = body
    if not path:
        raise CheckpointError(f"--models {spec}: no {noun}; give {prefix}{noun} or {prefix}{noun}:HxW")
    return Path(path).expanduser(), size


def file_family(name: str, prefix: str, parse: Callable[[str], tuple], load: Callable[..., tuple[VOModel, object]],
                display: Callable[[str, object], str], help: str = "", conventions: dict | None = None) -> ModelFamily:
    """Register a family whose spec is ``PREFIX:PATH[...]``: ``parse(spec)`` gives the path first
    (then whatever else ``load`` takes, e.g. the input size) or raises :class:`CheckpointError`,
    and ``load(*parse(spec))`` loads it; the family's files are that path."""

    def files(spec: str) -> list[Path]:
        try:
            return [Path(parse(spec)[0])]
        except CheckpointError:  # the loader reports a bad spec
            return []

    return register_family(ModelFamily(name=name, prefix=prefix, load=lambda spec: load(*parse(spec)), files=files,
                                       display=display, help=help, conventions=dict(conventions or {})))


def families() -> list[ModelFamily]:
    """Every registered family (the built-in ones imported first)."""
    global _loaded
    if not _loaded:
        _loaded = True
        for module in BUILTIN_FAMILIES:
            importlib.import_module(module)
    return list(_FAMILIES.values())


def family_for(spec: str) -> ModelFamily:
    """The family whose prefix ``spec`` starts with (the longest), else the default family."""
    found = [f for f in families() if f.prefix is not None and spec.startswith(f.prefix)]
    if found:
        return max(found, key=lambda f: len(f.prefix))
    default = [f for f in families() if f.prefix is None]
    if not default:
        raise CheckpointError(f"--models {spec}: no model family takes it; prefixes: "
                              f"{', '.join(f.prefix for f in families() if f.prefix)}")
    return default[0]


def load_model(spec: str, device: torch.device | str = "cpu") -> tuple[VOModel, object]:
    """The model named by ``spec`` and its checkpoint or card, on ``device``, in eval mode."""
    model, card = family_for(spec).load(spec)
    return model.to(device).eval(), card


def model_files(spec: str) -> list[Path]:
    """The files ``spec`` names, without loading them."""
    return family_for(spec).files(spec)


def _short(stem: str) -> str:
    if len(stem) <= MAX_STEM and not set(stem) & set("/\\\0"):
        return stem
    clean = "".join("_" if c in "/\\\0" else c for c in stem)
    return f"{clean[:MAX_STEM - 9]}-{hashlib.sha256(stem.encode()).hexdigest()[:8]}"


def display_name(spec: str, card) -> str:
    """Short name for tables, figures and file names: the family's name for the model, each part
    shortened to a legal file name."""
    name = family_for(spec).display(spec, card)
    head, sep, rest = name.partition(":")
    return head + sep + ":".join(_short(part) for part in rest.split(":")) if sep else _short(name)


def _identity(spec: str, card) -> tuple:
    """What makes two loaded models the same one: their family, files and input size."""
    files = tuple(str(Path(p).expanduser().resolve()) for p in model_files(spec))
    return family_for(spec).name, files, tuple(getattr(card, "input_size", ()) or ())


def _with_folders(name: str, folders: tuple[str, ...]) -> str:
    """``name`` with ``folders`` (outermost first) before its model part: monodepth2:a_weights_19."""
    head, sep, rest = name.partition(":")
    if not sep:
        head, rest = "", name
    model, sep2, tail = rest.partition(":")
    part = _short("_".join((*folders, model)))
    return (f"{head}:" if sep else "") + part + (f":{tail}" if sep2 else "")


def distinct_names(entries: list[tuple[str, object]]) -> list[str]:
    """The display names of models loaded together, ``entries`` (spec, checkpoint or card) in
    order. Different models whose names clash (two folders ``a/weights_19``, ``b/weights_19``)
    get the shortest suffix of their folders that tells them apart, joined by ``_`` because the
    names name files (monodepth2:a_weights_19, monodepth2:b_weights_19); the same model twice,
    or models that no folder tells apart, is a one-line error."""
    names = [display_name(spec, card) for spec, card in entries]
    for name in sorted(set(names)):
        group = [k for k, n in enumerate(names) if n == name]
        if len(group) < 2:
            continue
        ids = [_identity(*entries[k]) for k in group]
        specs = [entries[k][0] for k in group]
        for i in range(len(group)):
            same = next((j for j in range(i + 1, len(group)) if ids[j] == ids[i]), None)
            if same is not None:
                raise CheckpointError(f"--models names {name} twice ({specs[i]} and {specs[same]} are the same "
                                      "model); give each model once")
        if not all(files for _, files, _ in ids):
            raise CheckpointError(f"--models names {name} twice ({specs[0]} and {specs[1]}), and no file tells "
                                  "them apart; give each model once")
        parents = [Path(files[0]).parent.parts[1:] for _, files, _ in ids]  # the folders, root left out
        others = set(names) - {name}
        for depth in range(1, max(len(p) for p in parents) + 1):
            candidate = [_with_folders(name, p[-depth:]) for p in parents]
            if len(set(candidate)) == len(candidate) and not others & set(candidate):
                for k, new in zip(group, candidate):
                    names[k] = new
                break
        else:
            raise CheckpointError(f"--models names {name} twice ({specs[0]} and {specs[1]}), and their folders do "
                                  "not tell them apart (another input size of the same files?); give each model once")
    return names


def stem_name(prefix: str, path) -> str:
    """``prefix:stem`` of a file (the display name most families give)."""
    return f"{prefix}:{Path(path).stem}"
