"""Results as rich tables in the paper's column order, and JSON files."""

from __future__ import annotations

import json
from pathlib import Path

from rich.table import Table

from camless_wild.eval.depth import METRIC_KEYS
from camless_wild.io import write_text_atomic

HEADERS = {
    "abs_rel": "abs_rel",
    "sq_rel": "sq_rel",
    "rmse": "rmse",
    "rmse_log": "rmse_log",
    "delta1": "δ<1.25",
    "delta2": "δ<1.25²",
    "delta3": "δ<1.25³",
}


def depth_table(title: str, rows: dict[str, dict]) -> Table:
    t = Table(title=title)
    t.add_column("")
    for k in METRIC_KEYS:
        t.add_column(HEADERS[k], justify="right")
    t.add_column("scale med ± std", justify="right")
    t.add_column("images", justify="right")
    for name, m in rows.items():
        scale = f"{m['scale_median']:.3f} ± {m['scale_std']:.3f}" if m.get("scale_median") is not None else "-"
        t.add_row(name, *[f"{m[k]:.3f}" for k in METRIC_KEYS], scale, str(m.get("n_images", "")))
    return t


def intrinsics_table(title: str, rows: dict[str, dict]) -> Table:
    t = Table(title=title)
    for c in ("", "fx/W", "fy/H", "cx/W", "cy/H", "pairs"):
        t.add_column(c, justify="right" if c else "left")
    for name, s in rows.items():
        t.add_row(
            f"{name} learned",
            *[f"{s[k]['mean']:.4f} ± {s[k]['std']:.4f}" for k in ("fx", "fy", "cx", "cy")],
            str(s["n_pairs"]),
        )
        if "reference" in s["fx"]:
            t.add_row(f"{name} reference", *[f"{s[k]['reference']:.4f}" for k in ("fx", "fy", "cx", "cy")], "")
            t.add_row(
                f"{name} error",
                *[f"{s[k]['abs_error']:.4f} ({s[k]['pct_error']:.1f} %)" for k in ("fx", "fy", "cx", "cy")],
                "",
            )
    return t


def ate_table(title: str, rows: dict[str, dict], label: str = "dataset", pairs: bool = False) -> Table:
    """ATE mean ± std per row (rows without ATE are left out); with pairs, the number of frame pairs."""
    t = Table(title=title)
    for c in (label, "ATE mean ± std") + (("pairs",) if pairs else ()):
        t.add_column(c)
    for name, r in rows.items():
        if "ate_mean" in r:
            t.add_row(name, f"{r['ate_mean']:.4f} ± {r['ate_std']:.4f}", *((str(r["n_pairs"]),) if pairs else ()))
    return t


def shards_json(result: dict) -> dict:
    """`eval shards` as JSON: with one dataset, its metrics also at the top level under the paper's keys, and its name as split."""
    flat = dict(result)
    if len(result["datasets"]) == 1:
        name, only = next(iter(result["datasets"].items()))
        flat.update({k: v for k, v in only.items() if k != "intrinsics"})
        flat["split"] = name
    return flat


def json_text(result: dict) -> str:
    """The JSON document camless writes for a result (indented, one trailing newline)."""
    return json.dumps(result, indent=2, default=str) + "\n"


def write_json(path: Path, result: dict) -> Path:
    """Atomically (camless_wild.io's rules for symlinks, FIFOs and system paths)."""
    return write_text_atomic(Path(path), json_text(result))
