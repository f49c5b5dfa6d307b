"""Semantic masks from a segmentation network, written as Cityscapes label-id PNGs that the
consistency analysis reads back (``MaskFolder(..., encoding="ids")``).

A *segmenter* is any callable that takes a batch of RGB frames, ``uint8 (N, H, W, 3)``, and
returns their label maps, ``(N, H, W)`` integers in Cityscapes label ids (road 7, car 26, ...).
:class:`HFSegmenter` is one for Hugging Face ``transformers`` semantic-segmentation models
(SegFormer, BEiT, DPT, UperNet, MobileViT, ...): the folder ``save_pretrained`` writes, or a hub
name where the network allows.

A model's classes (its ``config.id2label`` names) are mapped to Cityscapes label ids by name,
case, spaces, dashes and underscores aside ("traffic_light", "TrafficLight" and "traffic light"
are one class), plus a few common aliases. Models trained on other label sets need a class map:

* a JSON file (or a dict) ``{"tarmac": "road", "sky_blue": "sky", "3": 26}``: keys are the
  model's label names (or, for unnamed classes, its class indices); values Cityscapes class
  names or label ids;
* ``"cityscapes-train-ids"``: model class k is Cityscapes train id k (0..18, 255 void), for
  checkpoints whose classes are unnamed (``LABEL_0`` ...);
* ``"cityscapes-ids"``: model class k is Cityscapes label id k.

Names the mapping cannot place raise one :class:`DataError` listing all of them.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from avo_xai._opencv import read_image
from avo_xai.data.labels import CITYSCAPES_LABELS, TRAIN_ID_VOID
from avo_xai.errors import AvoXaiError, DataError

EXTRA_HINT = "pip install 'avo-xai[segment]'"
BUILTIN_CLASS_MAPS = ("cityscapes-train-ids", "cityscapes-ids")
MANIFEST_KIND = "segment"
PREVIEW_DIR = "preview"
PREVIEW_ALPHA = 0.55  # weight of the class colours over the frame in the previews
CACHE_VERSION = 2  # 2: keyed by the class lookup and the processor too
_LISTED = 10  # names shown in an error before "... (N in all)"

#: Cityscapes label id -> (name, colour), for the evaluated and void classes stored in masks
_BY_ID = {lab.id: lab for lab in CITYSCAPES_LABELS if lab.id >= 0}
_BY_TRAIN_ID = {lab.train_id: lab for lab in CITYSCAPES_LABELS if 0 <= lab.train_id < TRAIN_ID_VOID}
_UNLABELED = 0
# colour of each label id 0..255 (ids a mask never holds stay black)
_PALETTE = np.zeros((256, 3), np.uint8)
for _lab in _BY_ID.values():
    _PALETTE[_lab.id] = _lab.color


def _norm(name: str) -> str:
    """A label name reduced to lower-case letters and digits, so spellings compare equal."""
    return re.sub(r"[^a-z0-9]", "", str(name).lower())


# other spellings of Cityscapes classes that segmentation checkpoints use
_ALIASES = {
    "motorbike": "motorcycle", "bike": "bicycle", "pedestrian": "person", "unlabelled": "unlabeled",
    "void": "unlabeled", "ignore": "unlabeled", "trafficsignal": "traffic light",
    "guardrail": "guard rail", "railtrack": "rail track",
    "licenseplate": "car",  # Cityscapes' plate (id -1) lies on a car; label-id images store it as car
}
_CITYSCAPES_BY_NAME = {_norm(lab.name): lab.id for lab in _BY_ID.values()}
_CITYSCAPES_BY_NAME.update({k: _CITYSCAPES_BY_NAME[_norm(v)] for k, v in _ALIASES.items()})


@runtime_checkable
class Segmenter(Protocol):
    """What :func:`write_masks` needs: RGB frames ``uint8 (N, H, W, 3)`` -> label maps
    ``(N, H, W)`` in Cityscapes label ids. Any such callable works."""

    def __call__(self, images: np.ndarray) -> np.ndarray: ...


def cityscapes_id(name: str) -> int | None:
    """The Cityscapes label id of a class name (any case or spacing, or an alias), else None."""
    return _CITYSCAPES_BY_NAME.get(_norm(name))


def _shown(items: Sequence[str]) -> str:
    text = ", ".join(repr(s) for s in items[:_LISTED])
    return text + (f", ... ({len(items)} in all)" if len(items) > _LISTED else "")


def read_class_map(path: str | os.PathLike) -> dict[str, str | int]:
    """A class map JSON file: an object of model label name (or class index) -> Cityscapes
    class name or label id. Problems raise a one-line :class:`DataError` naming the file."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError(f"class map {path} does not exist; give a JSON file mapping the model's class names "
                        f"to Cityscapes classes, or one of {', '.join(BUILTIN_CLASS_MAPS)}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"class map {path} cannot be read ({exc})") from None
    except RecursionError:
        raise DataError(f"class map {path} is nested too deeply to be a class map; give a flat JSON object") from None
    except json.JSONDecodeError as exc:
        raise DataError(f"class map {path} is not valid JSON (line {exc.lineno}: {exc.msg})") from None
    if not isinstance(doc, dict) or not doc:
        raise DataError(f"class map {path} must be a non-empty JSON object of model class name -> Cityscapes "
                        'class name or label id, e.g. {"tarmac": "road", "sky_blue": "sky"}')
    return doc


def cityscapes_lookup(id2label: Mapping[int, str], class_map: Mapping[str, Any] | str | os.PathLike | None = None,
                      source: str = "the segmenter",
                      class_map_option: str = "--class-map") -> tuple[np.ndarray, dict[str, str]]:
    """A lookup table from a model's class indices to Cityscapes label ids, and the mapping it
    encodes (model label name -> Cityscapes class name), from the model's ``id2label`` and an
    optional class map (see the module docstring). Every name that cannot be placed is listed
    in one :class:`DataError`; ``source`` and ``class_map_option`` only word the messages."""
    try:
        labels = {int(k): str(v) for k, v in id2label.items()}
    except (TypeError, ValueError, OverflowError):
        raise DataError(f"{source}: config.id2label has keys that are not class indices; give a "
                        "semantic-segmentation model") from None
    if not labels or min(labels) < 0:
        raise DataError(f"{source} has no classes (config.id2label is empty or has negative ids); "
                        "give a semantic-segmentation model")
    if max(labels) >= MAX_CLASSES:
        raise DataError(f"{source}: config.id2label has class index {max(labels)}, beyond the {MAX_CLASSES} "
                        "classes of any segmentation model; fix config.json")
    where = "class map"
    explicit: dict[int, int] = {}
    if isinstance(class_map, str) and class_map in BUILTIN_CLASS_MAPS:
        explicit = _builtin_map(labels, class_map, source)
    elif class_map is not None:
        if not isinstance(class_map, Mapping):
            where = f"class map {class_map}"
            class_map = read_class_map(class_map)
        explicit = _explicit_map(labels, class_map, source, where)
    lut = np.full(max(labels) + 1, _UNLABELED, np.uint8)
    mapping: dict[str, str] = {}
    missing: list[str] = []
    for k, name in sorted(labels.items()):
        value = explicit.get(k, cityscapes_id(name))
        if value is None:
            missing.append(name)
            continue
        lut[k] = value
        mapping[name] = _BY_ID[value].name
    if missing:
        unnamed = all(re.fullmatch(r"LABEL_\d+", n) for n in labels.values())
        hint = (f"; its classes are unnamed (LABEL_0 ...): if they are Cityscapes train ids pass "
                f"{class_map_option} cityscapes-train-ids" if unnamed else "")
        raise DataError(f"{source} has {len(missing)} of {len(labels)} classes that are not Cityscapes classes: "
                        f"{_shown(missing)}; pass {class_map_option} FILE.json mapping each to a Cityscapes class "
                        f'name or label id, e.g. {{"{missing[0]}": "road"}}{hint}')
    return lut, mapping


def _builtin_map(labels: dict[int, str], which: str, source: str) -> dict[int, int]:
    if which == "cityscapes-ids":
        bad = [k for k in labels if k not in _BY_ID]
        table = {k: k for k in labels if k in _BY_ID}
    else:
        bad = [k for k in labels if k not in _BY_TRAIN_ID and k != TRAIN_ID_VOID]
        table = {k: (_BY_TRAIN_ID[k].id if k in _BY_TRAIN_ID else _UNLABELED) for k in labels if k not in bad}
    if bad:
        raise DataError(f"{source} has class indices {', '.join(map(str, bad[:_LISTED]))} that are not "
                        f"{which.replace('-', ' ')}; pass a class map JSON file instead")
    return table


def _explicit_map(labels: dict[int, str], class_map: Mapping[str, Any], source: str, where: str) -> dict[int, int]:
    by_name: dict[str, list[int]] = {}
    for k, name in labels.items():
        by_name.setdefault(_norm(name), []).append(k)
    table: dict[int, int] = {}
    unknown_keys, bad_values = [], []
    for key, value in class_map.items():
        ks = by_name.get(_norm(key))
        if ks is None and str(key).strip().isdigit() and int(key) in labels:
            ks = [int(key)]
        if ks is None:
            unknown_keys.append(str(key))
            continue
        if isinstance(value, bool):
            target = None
        elif isinstance(value, int):
            target = value if value in _BY_ID else None
        elif isinstance(value, str) and value.strip().isdigit():
            target = int(value) if int(value) in _BY_ID else None
        elif isinstance(value, str):
            target = cityscapes_id(value)
        else:
            target = None
        if target is None:
            bad_values.append(f"{key}: {value!r}")
            continue
        table.update({k: target for k in ks})
    if unknown_keys:
        raise DataError(f"{where} names classes that {source} does not have: {_shown(unknown_keys)}; its classes "
                        f"are {_shown(list(labels.values()))}")
    if bad_values:
        known = ", ".join(lab.name for lab in _BY_ID.values() if not lab.ignore)
        raise DataError(f"{where} maps to values that are not Cityscapes classes: {_shown(bad_values)}; give a "
                        f"Cityscapes class name ({known}, or unlabeled) or a label id 0..33")
    return table


def _import_transformers():
    try:
        import transformers
    except ImportError:
        raise AvoXaiError(f"segmentation models need the transformers package: {EXTRA_HINT}") from None
    return transformers


@contextlib.contextmanager
def _quiet_transformers(transformers):
    """Silence transformers' loading chatter (progress bars, backend fallbacks) for one load."""
    import logging as std_logging

    logging = transformers.utils.logging
    verbosity = logging.get_verbosity()
    bars = logging.is_progress_bar_enabled()
    hub = std_logging.getLogger("huggingface_hub")  # its retries on a missing network
    hub_level = hub.level
    logging.set_verbosity_error()
    logging.disable_progress_bar()
    hub.setLevel(std_logging.ERROR)
    try:
        yield
    finally:
        logging.set_verbosity(verbosity)
        hub.setLevel(hub_level)
        if bars:
            logging.enable_progress_bar()


_HUB_NAME = re.compile(r"[A-Za-z0-9][\w.-]*(/[\w.-]+)?")
#: class indices of a segmenter are below this (ADE20K has 150, Mapillary 124): a larger one in a
#: config is a mistake, and the lookup table would take its size in memory
MAX_CLASSES = 65536
WEIGHT_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth", ".h5", ".msgpack")


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class HFSegmenter:
    """A Hugging Face semantic-segmentation model as a :class:`Segmenter`: frames are prepared
    by the model's own image processor, the logits upsampled (bilinear) to the frame size, the
    argmax mapped to Cityscapes label ids. Build it with :meth:`from_pretrained`."""

    def __init__(self, model, processor, lookup: np.ndarray, mapping: dict[str, str], source: str,
                 device="cpu", size: tuple[int, int] | None = None, files: dict[str, str] | None = None,
                 revision: str | None = None) -> None:
        import torch

        self.model = model.eval().to(device)
        self.processor = processor
        self.device = torch.device(device)
        self.lookup = np.asarray(lookup, np.uint8)
        self.mapping = dict(mapping)
        self.source = source
        self.size = tuple(size) if size else None
        self.files = dict(files or {})
        self.revision = revision
        self._lut = torch.as_tensor(self.lookup, dtype=torch.uint8, device=self.device)

    def __repr__(self) -> str:
        return f"HFSegmenter({self.source!r}, {len(self.mapping)} classes, {self.device})"

    @classmethod
    def from_pretrained(cls, path_or_name: str | os.PathLike, device="cpu",
                        class_map: Mapping[str, Any] | str | os.PathLike | None = None,
                        size: tuple[int, int] | None = None,
                        class_map_option: str = "--class-map") -> HFSegmenter:
        """Load a model folder written by ``save_pretrained`` (offline) or a hub name (needs
        the network or the hub cache) with its image processor; ``size`` (H, W) overrides the
        processor's input size; ``class_map`` as in :func:`cityscapes_lookup`."""
        transformers = _import_transformers()
        text = str(path_or_name)
        folder = Path(text).expanduser()
        local = folder.exists() or not _HUB_NAME.fullmatch(text)
        if local:
            if not folder.is_dir():
                raise DataError(f"segmenter {text} is not a folder; give the folder a model's save_pretrained "
                                "wrote (config.json, model.safetensors, preprocessor_config.json)")
            if not (folder / "config.json").is_file():
                raise DataError(f"segmenter folder {folder} has no config.json, so save_pretrained did not write "
                                "it; give the folder of a saved transformers model")
        where = str(folder) if local else text
        kwargs = {"local_files_only": True} if local or _in_hub_cache(text) else {}
        with _quiet_transformers(transformers):
            try:
                model = transformers.AutoModelForSemanticSegmentation.from_pretrained(where, **kwargs)
            except ValueError as err:  # transformers' word for "not a model of this kind"
                raise DataError(f"segmenter {where} cannot be loaded as a semantic-segmentation model "
                                f"({_first_line(err)}); give e.g. a SegFormer, BEiT, DPT or UperNet "
                                "checkpoint") from None
            except Exception as err:  # missing, corrupt or unreachable files, in whatever class the hub raises
                if local:
                    raise DataError(f"segmenter folder {folder} cannot be loaded ({_first_line(err)}); save the "
                                    "model again with save_pretrained") from None
                raise DataError(f"segmenter {text} is not a local folder and cannot be fetched from the Hugging "
                                f"Face hub ({_first_line(err)}); download it where the network allows and pass "
                                "the folder save_pretrained wrote (HF_HUB_OFFLINE=1 skips the network)") from None
            try:
                processor = transformers.AutoImageProcessor.from_pretrained(where, **kwargs)
            except Exception as err:
                raise DataError(f"segmenter {where} has no usable image processor ({_first_line(err)}); save it "
                                f"beside the model: processor.save_pretrained({where!r})") from None
        lookup, mapping = cityscapes_lookup(model.config.id2label, class_map, source=f"segmenter {where}",
                                            class_map_option=class_map_option)
        files = {}
        if local:  # the weights and every configuration (id2label, the processor's settings)
            files = {p.name: sha256_file(p) for p in sorted(folder.iterdir())
                     if p.is_file() and (p.suffix in WEIGHT_SUFFIXES or p.suffix == ".json")}
        revision = getattr(model.config, "_commit_hash", None)
        return cls(model, processor, lookup, mapping, str(folder.resolve()) if local else text, device=device,
                   size=size, files=files, revision=revision)

    def describe(self) -> dict:
        """What a manifest records about this segmenter."""
        return {"type": "transformers", "model": self.source, "architecture": type(self.model).__name__,
                "weights_sha256": self.files, "revision": self.revision, "input_size": list(self.size or ()),
                "processor": type(self.processor).__name__, "id2label_to_cityscapes": self.mapping,
                # class index -> Cityscapes id: what the masks depend on (a swapped id2label keeps the names)
                "lookup_sha256": hashlib.sha256(np.ascontiguousarray(self.lookup).tobytes()).hexdigest()[:16],
                "processor_config": _processor_config(self.processor)}

    def __call__(self, images: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        """Label maps ``uint8 (N, H, W)`` in Cityscapes label ids for RGB ``uint8 (N, H, W, 3)``."""
        import torch
        import torch.nn.functional as F

        images = [np.asarray(im) for im in images]
        if not images:
            return np.zeros((0, 0, 0), np.uint8)
        call: dict[str, Any] = {"return_tensors": "pt"}
        if self.size:
            call["size"] = {"height": int(self.size[0]), "width": int(self.size[1])}
        if getattr(self.processor, "do_center_crop", False):
            call["do_center_crop"] = False  # a crop would shift the labels against the frame
        pixels = self.processor(images=images, **call)["pixel_values"].to(self.device)
        with torch.inference_mode():
            logits = self.model(pixel_values=pixels).logits
            out = []
            for k, im in enumerate(images):  # one frame at a time: full-size logits are large
                up = F.interpolate(logits[k:k + 1].float(), size=im.shape[:2], mode="bilinear", align_corners=False)
                out.append(self._lut[up.argmax(1)[0]].cpu().numpy())
        return np.stack(out)


def _in_hub_cache(name: str) -> bool:
    """Whether the hub cache already holds a model's config (then no network is asked)."""
    try:
        from huggingface_hub import try_to_load_from_cache

        return isinstance(try_to_load_from_cache(name, "config.json"), str)
    except Exception:  # an old or missing huggingface_hub: ask the hub as transformers would
        return False


def _first_line(err: BaseException) -> str:
    lines = [s.strip() for s in str(err).splitlines() if s.strip()]
    return lines[0][:200] if lines else type(err).__name__


def load_segmenter(spec: str | os.PathLike | Segmenter, device="cpu",
                   class_map: Mapping[str, Any] | str | os.PathLike | None = None,
                   size: tuple[int, int] | None = None, class_map_option: str = "--class-map") -> Segmenter:
    """A callable segmenter as it is, else :meth:`HFSegmenter.from_pretrained` of the name."""
    if callable(spec):
        return spec
    return HFSegmenter.from_pretrained(spec, device=device, class_map=class_map, size=size,
                                       class_map_option=class_map_option)


def describe_segmenter(segmenter: Segmenter) -> dict:
    """The segmenter's own description when it has one, else its Python name."""
    describe = getattr(segmenter, "describe", None)
    if callable(describe):
        return describe()
    name = getattr(segmenter, "__qualname__", None) or type(segmenter).__qualname__
    return {"type": "callable", "name": f"{getattr(segmenter, '__module__', '?')}.{name}"}


def colorize(ids: np.ndarray) -> np.ndarray:
    """Cityscapes colours ``uint8 (H, W, 3)`` RGB of a label-id map."""
    return _PALETTE[np.asarray(ids, np.uint8)]


def preview(rgb: np.ndarray, ids: np.ndarray, alpha: float = PREVIEW_ALPHA) -> np.ndarray:
    """The class colours blended over the frame (RGB), for looking the masks over."""
    return cv2.addWeighted(colorize(ids), alpha, np.asarray(rgb, np.uint8), 1.0 - alpha, 0.0)


def _check_labels(ids, rgbs: list[np.ndarray], frames: list[int], who: str) -> np.ndarray:
    """The segmenter's output as uint8 label ids, checked: one (H, W) map per frame, integer
    Cityscapes label ids only (a wrong output would be read back as wrong classes)."""
    ids = np.asarray(ids)
    want = (len(rgbs), *rgbs[0].shape[:2])
    if ids.shape != want:
        raise DataError(f"segmenter {who} returned an array of shape {ids.shape} for frames {frames[0]}.."
                        f"{frames[-1]}; a segmenter returns (N, H, W) label ids, here {want}")
    if not np.issubdtype(ids.dtype, np.integer):
        raise DataError(f"segmenter {who} returned {ids.dtype} values; a segmenter returns integer Cityscapes "
                        "label ids")
    present = np.unique(ids).tolist()
    unknown = [v for v in present if v not in _BY_ID]
    if unknown:
        raise DataError(f"segmenter {who} returned values {', '.join(map(str, unknown[:_LISTED]))} that are not "
                        "Cityscapes label ids (0..33); map its classes to label ids (train ids 0..18 are "
                        "not label ids)")
    return ids.astype(np.uint8)


def _write_png(path: Path, image: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise DataError(f"cannot encode {path} as PNG")
    buf.tofile(str(path))


def write_masks(sequence, frames: Iterable[int], segmenter: Segmenter, out: str | os.PathLike, batch: int = 4,
                previews: bool = True, progress: bool = True, extra: dict | None = None) -> Path:
    """Segment ``frames`` of ``sequence`` (anything with ``load_rgb(i)`` and ``frame_path(i)``,
    e.g. a KittiSequence) and write ``out/<frame stem>.png`` (uint8 Cityscapes label ids),
    ``out/preview/<stem>.png`` (colours over the frame) and ``out/manifest.json`` (segmenter,
    weights hashes, class mapping, frames, pixel share per class), all at once or not at all."""
    from avo_xai._fs import atomic_dir
    from avo_xai._progress import tqdm
    from avo_xai.results import build_manifest, write_manifest

    frames = [int(f) for f in frames]
    if not frames:
        raise DataError("no frames to segment; give a non-empty frame range")
    if int(batch) < 1:
        raise DataError(f"batch {batch}: give a batch of 1 or more frames")
    batch = int(batch)
    described = describe_segmenter(segmenter)
    who = described.get("model") or described.get("name")
    counts = np.zeros(256, np.int64)
    started = time.perf_counter()
    with atomic_dir(out, what="masks folder") as tmp:
        if previews:
            (tmp / PREVIEW_DIR).mkdir()
        names = {}
        with tqdm(total=len(frames), desc="segment", unit="frame", disable=not progress) as bar:
            for s in range(0, len(frames), batch):
                chunk = frames[s:s + batch]
                rgbs = [sequence.load_rgb(i) for i in chunk]
                ids = _check_labels(segmenter(np.stack(rgbs)), rgbs, chunk, who)
                for i, rgb, m in zip(chunk, rgbs, ids):
                    stem = Path(sequence.frame_path(i)).stem
                    names[i] = f"{stem}.png"
                    _write_png(tmp / names[i], m)
                    if previews:
                        _write_png(tmp / PREVIEW_DIR / names[i], cv2.cvtColor(preview(rgb, m), cv2.COLOR_RGB2BGR))
                    counts += np.bincount(m.ravel(), minlength=256)
                bar.update(len(chunk))
        seconds = time.perf_counter() - started
        total = max(int(counts.sum()), 1)
        shares = {_BY_ID[v].name: round(int(c) / total, 6) for v, c in enumerate(counts) if c}
        data = {"root": str(getattr(sequence, "root", "")), "seq": getattr(sequence, "seq", None),
                "camera": getattr(sequence, "camera", None), "frames": [frames[0], frames[-1] + 1]}
        manifest = build_manifest(
            MANIFEST_KIND, parameters={"batch": batch, "previews": previews, "encoding": "ids",
                                       "label_set": "cityscapes-ids"},
            data=data, extra={"segmenter": described, "masks": names,
                              "pixel_share": shares, "seconds": round(seconds, 3),
                              "seconds_per_frame": round(seconds / len(frames), 4), **(extra or {})})
        write_manifest(tmp, manifest)
    return Path(out)


def cached_masks(sequence, frames: Iterable[int], segmenter: Segmenter, batch: int = 4,
                 progress: bool = True) -> tuple[Path, bool]:
    """Masks of ``frames`` in avo-xai's cache (``<cache>/segments/<key>``), segmented on first
    use; the key covers the segmenter (weights hashes, class mapping), the frame files (path,
    size, modification time) and the frames. Returns the folder and whether it was reused."""
    from avo_xai.data.builtin import cache_dir

    frames = [int(f) for f in frames]
    ident = {"v": CACHE_VERSION, "segmenter": describe_segmenter(segmenter), "frames": frames,
             "files": [_file_ident(Path(sequence.frame_path(i))) for i in frames]}
    key = hashlib.sha256(json.dumps(ident, sort_keys=True, default=str).encode()).hexdigest()[:24]
    folder = cache_dir() / "segments" / key
    if _masks_intact(folder, frames):
        return folder, True
    if folder.exists():  # a deleted, damaged or foreign entry: segmented again
        shutil.rmtree(folder, ignore_errors=True)
    write_masks(sequence, frames, segmenter, folder, batch=batch, previews=False, progress=progress)
    return folder, False


def _masks_intact(folder: Path, frames: list[int]) -> bool:
    """Whether a cached masks folder holds a readable uint8 label mask for every frame."""
    try:
        manifest = json.loads((folder / "manifest.json").read_text())
        names = {int(k): v for k, v in manifest["masks"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False
    for f in frames:
        name = names.get(f)
        if not isinstance(name, str) or "/" in name or "\\" in name:
            return False
        m = read_image(folder / name, cv2.IMREAD_UNCHANGED)
        if m is None or m.ndim != 2 or m.dtype != np.uint8:
            return False
    return True


def _processor_config(processor) -> str | None:
    """A hash of the image processor's settings (resize, normalisation), which the masks depend on."""
    try:
        return hashlib.sha256(processor.to_json_string().encode()).hexdigest()[:16]
    except Exception:  # a processor without transformers' serialisation
        return None


def _file_ident(path: Path) -> list:
    st = path.stat()
    return [str(path.resolve()), st.st_size, st.st_mtime_ns]
