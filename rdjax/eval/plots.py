"""Figures of the evaluation report (matplotlib, Agg backend; CLI/experiments layer only)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import matplotlib

from rdjax.io import atomic_write_bytes

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

COLORS = {
    "backstepping": "k",
    "mse": "tab:blue",
    "mod": "tab:red",
    "deeponet": "tab:green",
    "open-loop": "tab:gray",
    "finetuned": "tab:purple",
    "dagger": "tab:pink",
    "digital-backstepping": "tab:olive",
    "sampled-backstepping": "tab:orange",
    "kernel-operator": "tab:brown",
    "lti": "tab:cyan",
    "lti-finetuned": "navy",
}
LABELS = {
    "backstepping": "backstepping",
    "mse": "DeepONet-LSTM (MSE loss)",
    "mod": "DeepONet-LSTM (modified loss)",
    "deeponet": "DeepONet, no memory (ablation)",
    "open-loop": "open loop",
    "finetuned": "DeepONet-LSTM (closed-loop fine-tuned)",
    "dagger": "DeepONet-LSTM (modified loss + DAgger)",
    "digital-backstepping": "backstepping, observer fed samples of p",
    "sampled-backstepping": "backstepping, sampled and held",
    "kernel-operator": "kernel operator (learned k1, g1; exact law)",
    "lti": "DeepONet-LTI (modified loss)",
    "lti-finetuned": "DeepONet-LTI (closed-loop fine-tuned)",
}


def save(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def surfaces(t, x, fields: dict[str, np.ndarray], path: Path, *, title: str) -> None:
    """3-D surfaces u_bs, u_mse, u_mod and the differences u_bs - u_mse, u_bs - u_mod."""
    panels = [(k, fields[k]) for k in ("backstepping", "mse", "mod") if k in fields]
    for k in ("mse", "mod"):
        if k in fields:
            panels.append((f"backstepping - {k}", fields["backstepping"] - fields[k]))
    stride = max(1, len(t) // 200)
    T, Xg = np.meshgrid(t[::stride], x, indexing="ij")
    ncol = 3
    nrow = int(np.ceil(len(panels) / ncol))
    fig = plt.figure(figsize=(5.0 * ncol, 4.2 * nrow))
    for i, (name, F) in enumerate(panels):
        ax = fig.add_subplot(nrow, ncol, i + 1, projection="3d")
        ax.plot_surface(Xg, T, F[::stride], cmap="viridis", linewidth=0, antialiased=True)
        ax.set_xlabel("x")
        ax.set_ylabel("t")
        label = name if " - " in name else f"u ({LABELS.get(name, name)})"
        ax.set_title(label.replace("backstepping - ", "u_bs - u_"), fontsize=9)
        ax.view_init(elev=28, azim=-130)
    fig.suptitle(title)
    save(fig, path)


def control_inputs(t, Us: dict[str, np.ndarray], path: Path, *, title: str) -> None:
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for name, U in Us.items():
        ax.plot(t, U, color=COLORS.get(name), label=LABELS.get(name, name), lw=1.2,
                ls="--" if name == "backstepping" else "-")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("U(t) = u(1,t)")
    ax.set_title(title)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # clear of the inset
    # magnified inset: the tail, where the learned controls must keep driving U to zero
    ins = ax.inset_axes([0.42, 0.18, 0.35, 0.35])
    sel = t >= 0.15 * t[-1]
    for name, U in Us.items():
        ins.plot(t[sel], U[sel], color=COLORS.get(name), lw=1.0)
    # scale the inset to the controllers that track backstepping (the ablation and unstable
    # runs would otherwise hide the differences that matter)
    ref = Us.get("backstepping")
    if ref is not None:
        span = max(np.max(np.abs(ref[sel])), 1e-12)
        close = [U[sel] for U in Us.values() if np.max(np.abs(U[sel])) <= 5 * span]
        lo, hi = min(np.min(c) for c in close), max(np.max(c) for c in close)
        pad = 0.1 * (hi - lo + 1e-12)
        ins.set_ylim(lo - pad, hi + pad)
    ins.set_title("magnified: t >= %.2f s" % (0.15 * t[-1]), fontsize=7)
    ins.tick_params(labelsize=6)
    save(fig, path)


def l2_norms(t, l2s: dict[str, np.ndarray], path: Path, *, title: str) -> None:
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for name, l2 in l2s.items():
        ax.semilogy(t, np.maximum(l2, 1e-300), color=COLORS.get(name),
                    label=LABELS.get(name, name), lw=1.2)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("||u(., t)||_L2")
    ax.set_title(title)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    save(fig, path)


def open_loop(t, l2_by_nu: dict[float, np.ndarray], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(7.0, 4.0))
    for nu, l2 in l2_by_nu.items():
        ax.semilogy(t, l2, label=f"nu = {nu}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("||u(., t)||_L2")
    ax.set_title("Open loop (U = 0) from u0 = sin(pi x)")
    ax.legend()
    save(fig, path)


def training_losses(histories: dict[str, list[dict]], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(7.0, 4.0))
    for name, hist in histories.items():
        ep = [h.get("epoch") for h in hist]
        tr = [h.get("train_loss", h.get("train")) for h in hist]
        va = [h.get("val_loss", h.get("val")) for h in hist]
        c = COLORS.get(name)
        ax.semilogy(ep, tr, color=c, label=f"{LABELS.get(name, name)}: train")
        ax.semilogy(ep, va, color=c, ls="--", label=f"{LABELS.get(name, name)}: validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (normalised units)")
    ax.set_title("Training and validation loss")
    ax.legend(fontsize=7)
    save(fig, path)


def l2T_vs_nu(nus, l2T: dict[str, np.ndarray], path: Path, *, lo: float, hi: float) -> None:
    fig, ax = plt.subplots(figsize=(7.0, 4.0))
    for name, v in l2T.items():
        v = np.where(np.isfinite(v), v, 1e30)
        ax.semilogy(nus, np.maximum(v, 1e-300), "o-", color=COLORS.get(name),
                    label=LABELS.get(name, name), lw=1.0, ms=4)
    ax.axvspan(lo, hi, color="0.92", zorder=0, label="training range of nu")
    ax.axhline(1e-2, color="0.5", lw=0.8, ls="--")
    ax.set_xlabel("nu")
    ax.set_ylabel("||u(., T)||_L2")
    ax.set_title("Final state norm across nu (u0 = sin(pi x))")
    ax.legend(fontsize=7)
    save(fig, path)


def mismatch(scenarios: list[str], worst: dict[str, np.ndarray], path: Path) -> None:
    """The robustness study's mismatch rows: per controller, the largest norm u(T) over the
    scenario's nu, one scenario a column (log y; the stabilised line at 1e-2)."""
    fig, ax = plt.subplots(figsize=(max(7.0, 0.55 * len(scenarios)), 4.6))
    xs = np.arange(len(scenarios))
    for name, v in worst.items():
        v = np.where(np.isnan(v), np.nan, np.where(np.isfinite(v), v, 1e30))
        ax.semilogy(xs, np.maximum(v, 1e-300), "o-", color=COLORS.get(name),
                    label=LABELS.get(name, name), lw=0.8, ms=4)
    ax.axhline(1e-2, color="0.5", lw=0.8, ls="--")
    ax.set_xticks(xs)
    ax.set_xticklabels(scenarios, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("max over nu of ||u(., T)||_L2")
    ax.set_title("Plant mismatch (nu = 4.3, 6.5, 8.8; u0 = sin(pi x))")
    ax.legend(fontsize=7)
    save(fig, path)


def plot_history(history_path, png_path, *, title: str = "") -> None:
    """The paper's loss figure: training and validation loss per epoch, log y."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = [json.loads(s) for s in Path(history_path).read_text().splitlines() if s.strip()]
    if not recs:
        return
    ep = [r["epoch"] for r in recs]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    ax.semilogy(ep, [r["train_loss"] for r in recs], label="training")
    ax.semilogy(ep, [r["val_loss"] for r in recs], label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (normalised units)")
    if title:
        ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(png_path, buf.getvalue())
