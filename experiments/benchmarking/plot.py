"""The benchmark figure: cost against K, the training loop beside it, seeds, Table 3."""

from __future__ import annotations

from typing import Any

import numpy as np

from experiments.benchmarking.settings import critic_note

STYLES = {"mimo-tile": ("C0", "o", "MIMO tile"), "mimo-split": ("C2", "s", "MIMO split"),
          "ensemble": ("C3", "^", "naive ensemble")}


def _log_axes(ax, xticks):
    from matplotlib import ticker
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(xticks, [str(k) for k in xticks])
    ax.xaxis.set_minor_locator(ticker.NullLocator())
    ax.yaxis.set_major_locator(ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_locator(ticker.NullLocator())
    ax.grid(alpha=0.3)


def _per_variant(ax, rows, value, ks, **kw):
    for variant, (color, marker, label) in STYLES.items():
        pts = sorted((e["K"], value(e)) for e in rows
                     if e["variant"] == variant and value(e) is not None)
        if pts:
            ax.plot(*zip(*pts), color=color, marker=marker, label=label, **kw)


def _cost_panels(axes, results):
    entries, loop = results.get("throughput") or [], results.get("end_to_end") or []
    loop = [e for e in loop if e["ms_per_update"]]
    ks = sorted({e["K"] for e in entries} | {e["K"] for e in loop}) or [1]
    # A run without the throughput (or training-loop) section leaves its panels empty: a
    # log axis with nothing on it but the reference lines cannot be scaled.
    if entries:
        ax = axes[0]
        _per_variant(ax, entries, lambda e: e["cost_vs_single"], ks)
        ax.plot(ks, ks, color="grey", ls=":", lw=1, label="linear in K")
        ax.axhline(1.0, color="black", lw=0.6)
        _log_axes(ax, ks)
        ax.set(title="full update time / one dense net", xlabel="ensemble size K")
        ax.legend(fontsize=7)
        ax = axes[2]
        _per_variant(ax, entries, lambda e: e["memory"]["temp_vs_single"], ks)
        ax.axhline(1.0, color="black", lw=0.6)
        _log_axes(ax, ks)
        ax.set(title="XLA temporary bytes of the update / one dense net",
               xlabel="ensemble size K")
        ax.legend(fontsize=7)
    else:
        axes[0].set_axis_off()
        axes[2].set_axis_off()
    if not entries and not loop:
        axes[1].set_axis_off()
        return
    ax = axes[1]
    _per_variant(ax, entries, lambda e: e["ms_per_update"]["median"], ks)
    for variant, (color, marker, _) in STYLES.items():
        pts = sorted((e["K"], e["ms_per_update"]) for e in loop if e["variant"] == variant)
        if pts:
            ax.plot(*zip(*pts), color=color, marker=marker, ls="none", mfc="none", ms=11)
    ax.plot([], [], color="black", marker="o", mfc="none", ls="none", ms=11,
            label="training loop (open)")
    _log_axes(ax, ks)
    ax.set(title="ms per update (filled: bench; open: training loop)",
           xlabel="ensemble size K")
    ax.legend(fontsize=7)


def _seeds_panel(ax, seeds):
    if not seeds:
        ax.set_axis_off()
        return
    for i, name in enumerate(seeds["candidates"]):
        pts = sorted((r["S"], r["ratio"]) for r in seeds["rows"] if r["candidate"] == name)
        if pts:
            ax.plot(*zip(*pts), marker="os^Dv"[i % 5], label=name)
    ax.axhline(1.0, color="black", lw=0.6)
    ax.set_xscale("log", base=2)
    ax.set(title=f"S seeds: updates/s over S x one seed (K={seeds['K']})",
           xlabel="seeds S", ylabel="ratio (>= 1 pays)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def _table3_panel(ax, algos):
    if not algos:
        ax.set_axis_off()
        return
    entries, paper = algos["entries"], algos["paper_ratios"]
    names = list(dict.fromkeys(e["algo"] for e in entries))
    envs = list(dict.fromkeys(e["env"] for e in entries))
    width = 0.8 / (len(envs) + 1)
    x = np.arange(len(names))
    for j, env in enumerate(envs):
        by = {e["algo"]: e["time_vs_mimoq"] for e in entries if e["env"] == env}
        ax.bar(x + j * width, [by.get(n) or 0 for n in names], width, label=f"ours, {env}")
    ax.bar(x + len(envs) * width, [paper.get(n, {}).get("time", 0) for n in names], width,
           color="grey", label="paper (V100, hopper-medium)")
    ax.set_xticks(x + width * len(envs) / 2, names)
    ax.axhline(1.0, color="black", lw=0.6)
    ax.set(title="Table 3: time per gradient step / MIMO-Q", ylabel="x MIMO-Q")
    ax.legend(fontsize=7)


def write_plot(results: dict[str, Any], path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(16, 9))
    p, s = results["platform"], results["settings"]
    fig.suptitle(f"MIMO-Q cost on {p['backend']} / {p['device_kind']}, "
                 f"{p['threads_available']} threads, batch {s['batch_size']}, "
                 f"{'x'.join(map(str, s['hidden']))} nets"
                 f"{critic_note(s)}, load "
                 f"{(p.get('load_average_start') or [0])[0]:.1f}", fontsize=11)
    _cost_panels(axes[0], results)
    _seeds_panel(axes[1, 0], results.get("seeds"))
    _table3_panel(axes[1, 1], results.get("algorithms"))
    forward = results.get("forward") or []
    if forward:
        ks = sorted({e["K"] for e in forward})
        _per_variant(axes[1, 2], forward, lambda e: e["cost_vs_single"], ks)
        axes[1, 2].axhline(1.0, color="black", lw=0.6)
        _log_axes(axes[1, 2], ks)
        axes[1, 2].set(title="critic forward, K heads / one dense net",
                       xlabel="ensemble size K")
        axes[1, 2].legend(fontsize=7)
    else:
        axes[1, 2].set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
