"""The result tables the evaluation commands print, as text: segment's scores of NRC and the
baselines, the per-class table, depth order, the report joining segment and depth order, and
the ablation. Each reads what its command wrote (or returned), checked (results.py). A result
without scores (frames without instance maps) is shown as unscored. Imports no torch."""

from __future__ import annotations

from pathlib import Path

from nrc_data.run.fileio import read_json_object
from nrc_model.eval.configs import VARIANTS
from nrc_model.eval.results import ablation_columns, joined_identity, read_depth_order, read_segment, segment_columns


def format_table(rows, header) -> str:
    """Columns padded to their widest cell; floats to 3 decimals (a negative that rounds to zero
    as 0.000), None as "-"."""
    def cell(v):
        if isinstance(v, float):
            text = f"{v:.3f}"
            return "0.000" if text == "-0.000" else text
        return "-" if v is None else str(v)

    cells = [header] + [tuple(cell(v) for v in r) for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells)


def is_mask(metrics: dict) -> bool:
    """Was a segment result scored foreground against background (mask-only frames)?"""
    return metrics.get("truth") == "mask"


def segment_rows(metrics: dict) -> tuple[tuple[str, ...], list[tuple]]:
    """(header, rows) of segment's table from a metrics.json: the method (a per-frame one
    marked *), then each metric's column (of mask-only frames' table where they are), for NRC
    and each baseline."""
    columns = segment_columns(is_mask(metrics))
    methods = [("NRC", metrics)] + list(metrics["baselines"].items())
    rows = [(name if s["shared_labels"] else name + " *", *(s[key] for _, key in columns)) for name, s in methods]
    return ("method", *(h for h, _ in columns)), rows


def segment_title(metrics: dict) -> str:
    """The frames a segment result holds, and how many of them were scored."""
    title = f"{metrics['frames']} frames, protocol {metrics['protocol']}, {metrics['active_codes']} active codes"
    scored = metrics.get("scored_frames", metrics["frames"])
    if scored == 0:
        return title + ": nothing scored (no frame has an instance map)"
    if "nothing_scored" in metrics:
        return title + f": nothing scored ({metrics['nothing_scored']})"
    if is_mask(metrics):
        title += ", mask-only frames (one instance each): foreground against background"
    if scored < metrics["frames"]:
        return title + f" ({scored} scored; the others have no instance map)"
    return title


def segment_table(metrics: dict, extra: tuple[str, dict] | None = None) -> str:
    """segment's table of NRC and the baselines; ``extra``: (header, value by method name)."""
    header, rows = segment_rows(metrics)
    if extra:
        header, rows = header + (extra[0],), [r + (extra[1].get(r[0].removesuffix(" *")),) for r in rows]
    legend = (["IoU: per frame the best one segment's with the foreground / background; ARI fg/bg: per frame, every "
               "pixel; NMI: all frames pooled"] if is_mask(metrics) else
              ["ARI, FG-ARI: per frame the better of instance and class level; NMI, purity: all frames pooled"])
    return "\n".join([segment_title(metrics), format_table(rows, header), *legend,
                      "* labels per frame, no identity across frames: NMI and purity pool unrelated labels"])


def classes_table(seg_dir, frames: int) -> str:
    """The per-class table of a segment output directory (its classes.json), with its title."""
    path = Path(seg_dir) / "classes.json"
    classes = read_json_object(path, ("classes",), "nrc-model segment")["classes"]
    if not classes:
        return f"NRC's codes per class: no classes, no frame of the {frames} has an instance map ({path})"
    rows = [(c["class_name"], c["share"], c["code"], c["code_share_of_class"], c["code_purity"]) for c in classes]
    return "\n".join([f"NRC's codes per class, every pixel with an instance of {frames} frames ({path}):",
                      format_table(rows, ("class", "share", "its code", "code's share", "code purity"))])


def depth_order_title(result: dict) -> str:
    """The object pairs a depth-order result scored, and of how many frames."""
    scored = result.get("scored_frames", result["frames"])
    protocol = f", protocol {result['protocol']}" if "protocol" in result else ""  # older files: not recorded
    if scored == 0:
        return (f"depth order{protocol}: nothing scored (none of the {result['frames']} frames has both depth and an "
                "instance map)")
    if "nothing_scored" in result:
        return f"depth order{protocol}: nothing scored ({result['nothing_scored']})"
    return f"{result['n_pairs']} object pairs for depth order, from {scored} frames{protocol}"


def depth_order_table(result: dict) -> str:
    """depth-order's accuracy and pairs, for NRC and its baseline."""
    baseline = result["baseline"]
    return format_table([("NRC", result["accuracy"], result["n_pairs"]),
                         (baseline["name"], baseline["accuracy"], baseline["n_pairs"])], ("method", "accuracy", "pairs"))


def report(seg_dir, depth_order_json) -> tuple[str, list[str]]:
    """segment's table with a depth-order column, from the files the two commands wrote, and
    notes on what could not be checked; ValueError naming the file for a malformed one, or for
    results of another checkpoint, frame dataset, split or protocol than the other's."""
    seg = read_segment(seg_dir)
    do = read_depth_order(depth_order_json)
    notes = joined_identity({Path(seg_dir) / "metrics.json": seg, Path(depth_order_json): do})
    depth = {"NRC": do["accuracy"], "kmeans_rgb": do["baseline"]["accuracy"]}
    return depth_order_title(do) + "\n" + segment_table(seg, ("depth order", depth)), notes


def ablation_table(result: dict) -> str:
    """ablation.json's rows in the paper's order: the variant, then the ablation's columns."""
    rows = [result["rows"][v.name] for v in VARIANTS if v.name in result["rows"]]
    columns = ablation_columns()
    return format_table([(r["label"], *(r[key] for _, key in columns)) for r in rows],
                        ("variant",) + tuple(h for h, _ in columns))
