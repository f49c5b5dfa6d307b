"""The one writer of result folders: atomically (a temporary sibling renamed into place, or
nothing), with the manifest, the tables and files the analysis adds, its kind's figures drawn
from the folder and the report rebuilt from the folder, as ``avo-xai report --from`` does."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from avo_xai._fs import atomic_dir
from avo_xai.report.folder import Layout, ResultFolder
from avo_xai.report.html import figure_to_png, render_report
from avo_xai.results import ResultKind, build_manifest, checkpoint_record, write_manifest


class ResultWriter:
    """``with ResultWriter(KIND, out, parameters, ...) as w:`` then ``w.table(...)``,
    ``w.json(...)``, ``w.path(...)`` for files of the analysis's own, ``w.extra(...)`` for the
    manifest; on leaving the block the manifest, the figures and ``report.html`` are written and
    the folder moves into place. An error inside the block leaves nothing at ``out``.

    ``checkpoints``: name -> checkpoint or card of every model (recorded with path and sha256);
    ``data``: the data source's record; ``title`` / ``subtitle``: of the report page (the kind's
    ``title`` of the manifest by default)."""

    def __init__(self, kind: ResultKind, out, parameters: dict, checkpoints: dict | None = None,
                 data: dict | None = None, title: str | None = None, subtitle: str = "",
                 report: bool = True) -> None:
        self.kind, self.out = kind, Path(out)
        self.parameters, self.checkpoints, self.data = parameters, checkpoints or {}, data or {}
        self.title, self.subtitle, self.report = title, subtitle, report
        self._extra: dict = {}
        self._atomic = None
        self.folder: Path | None = None

    def __enter__(self) -> ResultWriter:
        self._atomic = atomic_dir(self.out)
        self.folder = self._atomic.__enter__()
        return self

    def path(self, name: str) -> Path:
        """A file of the folder (its parent folders made), for what the analysis writes itself."""
        p = self.folder / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def table(self, name: str, df: pd.DataFrame, index: bool = False) -> Path:
        p = self.path(name)
        df.to_csv(p, index=index)
        return p

    def json(self, name: str, value, indent: int | None = 1) -> Path:
        p = self.path(name)
        p.write_text(json.dumps(value, indent=indent, default=str))
        return p

    def extra(self, **entries) -> None:
        """Entries of the manifest beside the parameters, checkpoints and data."""
        self._extra.update(entries)

    def _finish(self) -> None:
        manifest = build_manifest(self.kind.name, self.parameters,
                                  checkpoints={n: checkpoint_record(c) for n, c in self.checkpoints.items()},
                                  data=self.data, extra=self._extra)
        write_manifest(self.folder, manifest)
        folder = ResultFolder(self.folder, manifest, self.kind)
        if self.kind.figure_files:
            for name, fig in folder.figures():
                (self.folder / f"{name}.png").write_bytes(figure_to_png(fig, dpi=self.kind.figure_dpi))
        if self.report:
            title = self.title or (self.kind.title(manifest) if self.kind.title else self.kind.name)
            render_report(self.folder / "report.html", title, folder.sections(Layout()), subtitle=self.subtitle)

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if exc_type is None:
                self._finish()
        except BaseException as err:
            self._atomic.__exit__(type(err), err, err.__traceback__)
            raise
        return self._atomic.__exit__(exc_type, exc, tb)
