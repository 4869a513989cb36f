"""The result tables the evaluation commands print, as text: segment's scores of NRC and the
baselines, the per-class table, depth order, the report joining segment and depth order, and
the ablation. Each reads what its command wrote (or returned). Imports no torch."""

from __future__ import annotations

import json
from pathlib import Path

from nrc_data.run.fileio import read_json_object
from nrc_model.eval.configs import VARIANTS

SEGMENT_COLUMNS = (("ARI", "ari"), ("FG-ARI", "fg_ari"), ("ARI inst", "ari_instance"), ("ARI class", "ari_class"),
                   ("FG inst", "fg_ari_instance"), ("FG class", "fg_ari_class"), ("NMI", "category_nmi"),
                   ("NMI fg", "category_nmi_fg"), ("purity fg", "code_purity_fg"))
SEGMENT_KEYS = ("frames", "protocol", "active_codes", "baselines", *(key for _, key in SEGMENT_COLUMNS))  # what it reads
ABLATION_COLUMNS = (("ARI", "ari"), ("FG-ARI class", "fg_ari_class"), ("NMI fg", "category_nmi_fg"),
                    ("codes", "active_codes"), ("PSNR", "final_psnr"), ("steps", "step"))


def format_table(rows, header) -> str:
    """Columns padded to their widest cell; floats to 3 decimals, None as "-"."""
    def cell(v):
        return "-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)

    cells = [header] + [tuple(cell(v) for v in r) for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in cells)


def segment_rows(metrics: dict) -> tuple[tuple[str, ...], list[tuple]]:
    """(header, rows) of segment's table from a metrics.json: the method (a per-frame one
    marked *), then SEGMENT_COLUMNS, for NRC and each baseline."""
    methods = [("NRC", metrics)] + list(metrics["baselines"].items())
    rows = [(name if s["shared_labels"] else name + " *", *(s[key] for _, key in SEGMENT_COLUMNS))
            for name, s in methods]
    return ("method", *(h for h, _ in SEGMENT_COLUMNS)), rows


def segment_table(metrics: dict, extra: tuple[str, dict] | None = None) -> str:
    """segment's table of NRC and the baselines; ``extra``: (header, value by method name)."""
    header, rows = segment_rows(metrics)
    if extra:
        header, rows = header + (extra[0],), [r + (extra[1].get(r[0].removesuffix(" *")),) for r in rows]
    title = f"{metrics['frames']} frames, protocol {metrics['protocol']}, {metrics['active_codes']} active codes"
    return "\n".join([title, format_table(rows, header),
                      "ARI, FG-ARI: per frame the better of instance and class level; NMI, purity: all frames pooled",
                      "* labels per frame, no identity across frames: NMI and purity pool unrelated labels"])


def classes_table(seg_dir, frames: int) -> str:
    """The per-class table of a segment output directory (its classes.json), with its title."""
    path = Path(seg_dir) / "classes.json"
    classes = json.loads(path.read_text())["classes"]
    rows = [(c["class_name"], c["share"], c["code"], c["code_share_of_class"], c["code_purity"]) for c in classes]
    return "\n".join([f"NRC's codes per class, every pixel with an instance of {frames} frames ({path}):",
                      format_table(rows, ("class", "share", "its code", "code's share", "code purity"))])


def depth_order_table(result: dict) -> str:
    """depth-order's accuracy and pairs, for NRC and its baseline."""
    baseline = result["baseline"]
    return format_table([("NRC", result["accuracy"], result["n_pairs"]),
                         (baseline["name"], baseline["accuracy"], baseline["n_pairs"])], ("method", "accuracy", "pairs"))


def report(seg_dir, depth_order_json) -> str:
    """segment's table with a depth-order column, from the files the two commands wrote."""
    seg = read_json_object(Path(seg_dir) / "metrics.json", SEGMENT_KEYS, "nrc-model segment")
    do = read_json_object(depth_order_json, ("accuracy", "n_pairs", "baseline"), "nrc-model depth-order")
    depth = {"NRC": do["accuracy"], "kmeans_rgb": do["baseline"]["accuracy"]}
    return f"{do['n_pairs']} object pairs for depth order\n" + segment_table(seg, ("depth order", depth))


def ablation_table(result: dict) -> str:
    """ablation.json's rows in the paper's order: the variant, then ABLATION_COLUMNS."""
    rows = [result["rows"][v.name] for v in VARIANTS if v.name in result["rows"]]
    return format_table([(r["label"], *(r[key] for _, key in ABLATION_COLUMNS)) for r in rows],
                        ("variant",) + tuple(h for h, _ in ABLATION_COLUMNS))
