"""A sweep's results files: results.json (a provenance block and the rows), results.csv (one line per row, list
columns as JSON text) and the figures (success and mean energy against each swept parameter, one line per planner
and value of the other parameters; clearance histograms per row). Every file is written atomically
(``runtime.files.write_atomic``).
"""

from __future__ import annotations

import csv
import io
import json
import os
import sys
from pathlib import Path

import numpy as np

from omega_jax.experiments.metrics import CLEARANCE_BINS
from omega_jax.runtime import machine
from omega_jax.runtime.files import write_atomic

__all__ = ["plot_results", "provenance", "read_csv", "read_json", "write_csv", "write_json"]


def provenance(args: dict | None = None) -> dict:
    """The command line, ``runtime.machine.machine_info`` (commit, CPU, device, versions) and ``args``."""
    return {"command": " ".join(sys.argv), **machine.machine_info(), "args": args or {}}


def write_json(path: str | os.PathLike, meta: dict, rows: list[dict]) -> Path:
    """{"meta": meta, "rows": rows} as JSON (non-finite floats as null)."""
    clean = lambda v: None if isinstance(v, float) and not np.isfinite(v) else v
    doc = {"meta": meta, "rows": [{k: clean(v) for k, v in r.items()} for r in rows]}
    return write_atomic(path, (json.dumps(doc, indent=1, default=str) + "\n").encode())


def read_json(path: str | os.PathLike) -> tuple[dict, list[dict]]:
    """(meta, rows) of a ``write_json`` file (nulls as nan)."""
    doc = json.loads(Path(path).read_text())
    return doc["meta"], [{k: float("nan") if v is None else v for k, v in r.items()} for r in doc["rows"]]


def write_csv(path: str | os.PathLike, rows: list[dict]) -> Path:
    """The rows as CSV: the union of their keys as columns (first row's order first), lists as JSON text."""
    columns = list(dict.fromkeys(k for r in rows for k in r))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, columns, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: json.dumps(v) if isinstance(v, (list, tuple)) else v for k, v in r.items()})
    return write_atomic(path, buffer.getvalue().encode())


def _parse(text: str):
    if text == "":
        return None
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    if text in ("True", "False"):
        return text == "True"
    if text.startswith("["):
        return json.loads(text)
    return text


def read_csv(path: str | os.PathLike) -> list[dict]:
    """The rows of a ``write_csv`` file, numbers, booleans and lists parsed back."""
    with open(path, newline="") as f:
        return [{k: _parse(v) for k, v in r.items()} for r in csv.DictReader(f)]


def _save(fig, path: Path) -> Path:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    return write_atomic(path, buffer.getvalue())


def plot_results(out: str | os.PathLike, rows: list[dict], swept: list[str]) -> list[Path]:
    """The figures in ``out``: sweep_<path>.png (success rate and mean energy of the successful plans against
    each swept path) and clearance.png (the clearance histogram of every row). Returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out, written = Path(out), []
    for path in swept:
        others = [p for p in swept if p != path]
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
        groups = {}
        for r in rows:
            groups.setdefault((r["planner"], *(r[p] for p in others)), []).append(r)
        for key, members in groups.items():
            members = sorted(members, key=lambda r: r[path])
            label = " ".join([key[0], *(f"{p}={v}" for p, v in zip(others, key[1:]))])
            x = [r[path] for r in members]
            axes[0].plot(x, [r["success_rate"] for r in members], "o-", label=label)
            axes[1].plot(x, [r["energy_mean"] for r in members], "o-", label=label)
        for ax, what in zip(axes, ("success rate", "mean energy (successful plans)")):
            ax.set_xlabel(path)
            ax.set_ylabel(what)
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        written.append(_save(fig, out / f"sweep_{path}.png"))
        plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 3.8))
    centres = 0.5 * (CLEARANCE_BINS[1:] + CLEARANCE_BINS[:-1])
    for r in rows:
        counts = np.asarray(r["clearance_histogram"], float)
        label = " ".join([r["planner"], *(f"{p}={r[p]}" for p in swept)])
        ax.step(centres, counts / max(1.0, counts.sum()), where="mid", label=label)
    ax.set_xlabel(f"clearance (m; the last bin: >= {CLEARANCE_BINS[-2]:.2f})")
    ax.set_ylabel("fraction of successful plans")
    ax.legend(fontsize=7)
    fig.tight_layout()
    written.append(_save(fig, out / "clearance.png"))
    plt.close(fig)
    return written
