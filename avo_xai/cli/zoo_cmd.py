"""``avo-xai zoo``: the shipped models with their training data, metrics and sha256."""

from __future__ import annotations

import json

import click


def _val(r: dict) -> str:
    if r.get("loss_weighting", "paper") == "paper":
        return f"val loss {r['val_loss']:.4f}"
    return (f"val loss {r['val_paper_loss']:.4f} (the paper's; trained on {r['loss_weighting']} axis weights, "
            f"{r['val_loss']:.4f} on them)")


def _cards() -> list[dict] | None:
    """The shipped models' cards (weights/cards.json), if every file is the one its card
    describes (same sha256); None otherwise. Reading them needs no torch."""
    import hashlib
    from pathlib import Path

    import avo_xai

    weights = Path(avo_xai.__file__).parent / "models" / "vonet" / "weights"
    try:
        rows = json.loads((weights / "cards.json").read_text())["cards"]
    except (OSError, ValueError, KeyError, TypeError, RecursionError):
        return None
    for r in rows:
        if not isinstance(r, dict) or not isinstance(r.get("file"), str) or "/" in r["file"]:
            return None
        path = weights / r["file"]
        if not path.is_file():
            return None
        if hashlib.sha256(path.read_bytes()).hexdigest() != r.get("sha256"):
            return None
        r["file"] = str(path)
    return rows


@click.command()
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
def zoo(as_json: bool) -> None:
    """List the shipped models."""
    rows = _cards()
    if rows is None:  # no cards, or weights that are not the ones they describe: read the weights
        from avo_xai.models.vonet import zoo as zoo_lib

        rows = zoo_lib.entries()
    if as_json:
        click.echo(json.dumps(rows, indent=2))
        return
    for r in rows:
        if not r["installed"]:
            click.echo(f"{r['name']:8s} not installed ({r['file']})")
            continue
        metrics = r["metrics"] or {}
        trel = ", ".join(f"{s}: {m['t_rel_percent']:.1f}%" for s, m in sorted(metrics.items())
                         if m.get("t_rel_percent") is not None) or "none recorded"
        click.echo(f"{r['name']:8s} {r['arch']}/{r['config']}  input {r['input_size']}  "
                   f"{r['parameters'] / 1e6:.2f} M params  {r['size_mb']} MB")
        click.echo(f"         trained on {r['training_data']} sequences {','.join(r['train_seqs'] or [])}, "
                   f"{r['epochs']} epochs ({r['training_minutes']} min), {_val(r)}")
        click.echo(f"         t_rel {trel}")
        looks = r.get("input_dependence") or {}
        for where, m in looks.items():
            click.echo(f"         looks ({where}, state held): static pair keeps {100 * m['static_share']:.0f}%, black "
                       f"pair {100 * m['black_share']:.0f}%, reversed pair tz {m['reversed_tz_ratio']:+.2f} of the real")
        click.echo(f"         sha256 {r['sha256']}")
