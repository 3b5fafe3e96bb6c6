"""What the environment benchmark prints and draws from its records (bench/environments.py).

A record is one environment flown with one algorithm preset in one obstacle mode (`obstacles`:
`map`, every obstacle charted; `sensor`, none; records written before the modes existed were
flown sensor only). `table` is the per-family table of one mode; `side_by_side` puts the modes'
headline figures next to each other; `plot_family` draws, per family, success, arrival time over
the obstacle-free time and the minimum obstacle clearance, one colour per mode.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["mode_of", "plot_family", "side_by_side", "table"]

MODE_COLOURS = {"map": "tab:green", "sensor": "tab:blue"}


def mode_of(record: dict[str, Any]) -> str:
    """The record's obstacle mode (`sensor` for records that predate the modes)."""
    return str(record.get("obstacles", "sensor"))


def _fmt(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _ratios(rs: list[dict[str, Any]]) -> list[float]:
    return [r["time_ratio"] for r in rs if r["time_ratio"] is not None]


def _median(xs: list[float]) -> float | None:
    return float(np.median(xs)) if xs else None


def _min(rs: list[dict[str, Any]], key: str) -> float | None:
    """The smallest `key` over `rs`; records written before a key existed count as unknown."""
    xs = [r[key] for r in rs if r.get(key) is not None]
    return min(xs) if xs else None


def _success(rs: list[dict[str, Any]]) -> str:
    ok = sum(r["success"] for r in rs)
    return f"{ok}/{len(rs)} ({100.0 * ok / len(rs):.0f} %)" if rs else "-"


def _row(name: str, rs: list[dict[str, Any]]) -> str:
    ratios = _ratios(rs)
    return (
        f"| {name} | {len(rs)} | {_success(rs)} | "
        f"{sum(r['arrived'] for r in rs)} | {sum(r['collisions'] > 0 for r in rs)} | "
        f"{_fmt(_median(ratios))} | "
        f"{_fmt(float(np.percentile(ratios, 90)) if ratios else None)} | "
        f"{sum(r['stuck_agent_s'] for r in rs):.0f} | {sum(r['stuck_agents'] > 0 for r in rs)} | "
        f"{_fmt(_min(rs, 'min_clearance_m'))} | {_fmt(_min(rs, 'min_separation_m'))} | "
        f"{_fmt(_min(rs, 'min_height_m'))} | "
        f"{np.median([r['wall_s'] + r['free_wall_s'] for r in rs]):.0f} |"
    )


def table(records: list[dict[str, Any]], families: tuple[str, ...]) -> str:
    """The markdown table of one mode's records: one row per family and one overall."""
    lines = [
        "| family | envs | success | arrived | runs with collisions | median T/T_free | "
        "p90 T/T_free | stuck agent-s | runs with stuck agents | min clearance m | "
        "min separation m | min height m | median wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for fam in families:
        rs = [r for r in records if r["family"] == fam]
        if rs:
            lines.append(_row(fam, rs))
    if records:
        lines.append(_row("**all**", records))
    return "\n".join(lines)


def side_by_side(records: list[dict[str, Any]], families: tuple[str, ...], modes: list[str]) -> str:
    """Success, median T/T_free, stuck agent-seconds and minimum clearance per family, one column
    per mode (`map | sensor`)."""
    heads = ["success", "median T/T_free", "stuck agent-s", "min clearance m"]
    sub = " | ".join(f"{h} ({' / '.join(modes)})" for h in heads)
    lines = [f"| family | envs | {sub} |", "|---|---|" + "---|" * len(heads)]
    groups = [(f, [r for r in records if r["family"] == f]) for f in families]
    for name, rs in [*groups, ("**all**", records)]:
        by = [[r for r in rs if mode_of(r) == m] for m in modes]
        if not any(by):
            continue
        cells = [
            " / ".join(_success(b) for b in by),
            " / ".join(_fmt(_median(_ratios(b))) for b in by),
            " / ".join(f"{sum(r['stuck_agent_s'] for r in b):.0f}" for b in by),
            " / ".join(_fmt(_min(b, "min_clearance_m")) for b in by),
        ]
        lines.append(f"| {name} | {max(len(b) for b in by)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_family(records: list[dict[str, Any]], family: str, path: Path) -> None:
    """Three panels for one family, one colour per mode: success rate; arrival time over the
    obstacle-free time against difficulty (failures as crosses on top); minimum obstacle
    clearance against difficulty (the 1 m line: the paper's clearance target)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rs = [r for r in records if r["family"] == family]
    modes = [m for m in MODE_COLOURS if any(mode_of(r) == m for r in rs)]
    fig, (a, b, c) = plt.subplots(1, 3, figsize=(14, 4.2))
    try:
        top = max(_ratios(rs) + [1.5]) * 1.1
        for k, mode in enumerate(modes):
            mine = [r for r in rs if mode_of(r) == mode]
            colour = MODE_COLOURS[mode]
            ok = [r for r in mine if r["success"] and r["time_ratio"] is not None]
            bad = [r for r in mine if not r["success"]]
            rate = 100.0 * sum(r["success"] for r in mine) / len(mine)
            a.bar(k, rate, color=colour)
            a.text(k, rate + 1.0, f"{sum(r['success'] for r in mine)}/{len(mine)}", ha="center")
            # The map's marks are large rings, the sensor's small dots: equal results overlap
            # visibly instead of hiding one mode.
            mark = (
                {"s": 70, "facecolors": "none", "edgecolors": colour}
                if k == 0
                else {
                    "s": 16,
                    "c": colour,
                }
            )
            x = [r["difficulty"] for r in ok]
            b.scatter(x, [r["time_ratio"] for r in ok], label=mode, **mark)
            b.scatter(
                [r["difficulty"] for r in bad],
                [top] * len(bad),
                c=colour,
                marker="x",
                s=70 if k == 0 else 30,
            )
            clr = [r for r in mine if r["min_clearance_m"] is not None]
            c.scatter(
                [r["difficulty"] for r in clr],
                [r["min_clearance_m"] for r in clr],
                label=mode,
                **mark,
            )
        a.set_xticks(range(len(modes)), modes)
        a.set(ylim=(0, 110), ylabel="success %", title=f"{family}: success (arrived, 0 collisions)")
        b.axhline(1.5, color="gray", ls="--", lw=0.8)
        b.set(xlabel="difficulty u", ylabel="arrival time / obstacle-free time")
        b.set_title("T / T_free (failures: crosses at the top)")
        c.axhline(1.0, color="gray", ls="--", lw=0.8)
        c.set(xlabel="difficulty u", ylabel="min obstacle clearance m", title="clearance")
        if modes:
            b.legend(loc="upper left")
            c.legend(loc="best")
        fig.tight_layout()
        fig.savefig(path, dpi=110)
    finally:
        plt.close(fig)
