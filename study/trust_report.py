"""The trust extension's figure (``agent/trust.py``): honest settling with trust on and off per
grid cell, and, given a run's export with ``trust``, its w_ij over time (honest -> adversary
and honest -> honest).  ``tools/trials.py`` writes ``OUT/trust.png`` when the grid has both
``--trust on,off``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runconfig.outputs import write_whole
from study.aggregate import CellSummary


def plot_trust(path: Path, summaries: list[CellSummary], export: Path | None = None) -> str:
    """Bars of honest-settled runs per cell, trust on against off; with ``export`` (an .npz
    with ``trust`` and ``role``) a second panel of its w_ij over time.  Returns a message."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "trust.png skipped: matplotlib is not installed"
    keys = []
    for s in summaries:
        c = s.cell
        key = (c.adversaries, c.kind, c.negotiate, c.bump)
        if key not in keys:
            keys.append(key)
    by = {(s.cell.adversaries, s.cell.kind, s.cell.negotiate, s.cell.bump, s.cell.trust): s
          for s in summaries}  # fmt: skip
    panels = 2 if export is not None else 1
    fig, axes = plt.subplots(1, panels, figsize=(6.5 * panels, 3.8), squeeze=False)
    ax = axes[0][0]
    pos = np.arange(len(keys))
    for off, tr, color in ((-0.2, False, "tab:gray"), (0.2, True, "tab:green")):
        frac = []
        for k in keys:
            s = by.get((*k, tr))
            frac.append(s.honest_settled / s.runs if s is not None and s.runs else np.nan)
        ax.bar(
            pos + off, np.nan_to_num(frac), 0.4, color=color, label=f"trust {'on' if tr else 'off'}"
        )
    ax.axhline(0.8, color="k", lw=0.8, ls="--", label="target 16/20")
    ax.set_xticks(pos)
    ax.set_xticklabels(["none" if a == 0 else f"{a} {k}" for a, k, *_ in keys], rotation=30)
    ax.set_ylabel("runs whose honest agents settle")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8, loc="upper center", ncols=3, bbox_to_anchor=(0.5, -0.22))
    ax.set_title("honest flock at rest and connected within 90 s", fontsize=10)
    if export is not None:
        z = np.load(export)
        w, role, t = z["trust"], z["role"], z["t"]
        honest = role == "honest"
        ax2 = axes[0][1]
        for i in np.flatnonzero(honest):
            for j in range(len(role)):
                if i == j or np.isnan(w[:, i, j]).all():
                    continue
                adv = not honest[j]
                style = {"color": "tab:red", "lw": 1.2} if adv else {"color": "tab:blue", "lw": 0.6}
                ax2.plot(t, w[:, i, j], alpha=0.9 if adv else 0.5, **style)
        ax2.plot([], [], color="tab:red", label="honest i -> adversary j")
        ax2.plot([], [], color="tab:blue", label="honest i -> honest j")
        ax2.axhline(0.5, color="k", lw=0.8, ls="--")
        ax2.set_xlabel("t (s)")
        ax2.set_ylabel("w_ij")
        ax2.set_ylim(-0.02, 1.02)
        ax2.legend(fontsize=8, loc="lower left")
        ax2.set_title(f"trust in one run: {Path(export).stem}", fontsize=10)
    fig.tight_layout()
    write_whole(path, lambda part: fig.savefig(part, dpi=110, format="png"))  # whole or none
    plt.close(fig)
    return f"plot: {path}"
