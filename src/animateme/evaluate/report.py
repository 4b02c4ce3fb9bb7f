"""The evaluation report: ``report.json`` (all numbers), ``report.md`` generated FROM that JSON
(so the two always agree; Table 1 shaped like the paper's), and PNG figures (matplotlib, Agg):
``per_frame_specificity.png`` (Fig. 4), ``heatmaps.png`` (Fig. 5: final-frame per-vertex error on
the face), ``confusion_matrices.png``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..utils import atomic_path, write_json_atomic, write_text_atomic

__all__ = ["write_report", "render_markdown", "render_texture_markdown", "fmt_num"]


def fmt_num(v, digits: int = 2) -> str:
    """Number formatting shared by the Markdown table (and the tests that compare it to the JSON)."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{float(v):.{digits}f}"


def render_markdown(results: dict) -> str:
    """Markdown report from the ``report.json`` dict (numbers formatted with :func:`fmt_num`)."""
    ds = results["dataset"]
    lines = ["# AnimateMe evaluation", ""]
    lines.append(f"Test set: {ds['test_animations']} held-out animations ({len(ds['test_subjects'])} test subjects, "
                 f"{len(ds['classes'])} expressions, {ds['frames']} frames, {ds['vertices']} vertices); "
                 f"{ds['train_animations']} training animations. Samples per test item for stochastic methods: "
                 f"{results['samples']} (deterministic methods: 1). Seed {results['seed']}.")
    clf = results.get("classifier") or {}
    if clf:
        lines.append("")
        lines.append(f"Expression classifier: PCA ({clf.get('pca_dim')} dims, fitted on the training animations' frames) "
                     f"+ LSTM ({clf.get('hidden')} hidden) + 2 FC; trained {clf.get('steps')} steps, seed {clf.get('seed')}; "
                     f"training accuracy {fmt_num(clf.get('train_accuracy'))} %. Saved as `{clf.get('path', '')}`.")
    lines += ["", "## Table 1", "", "| Method | Accuracy (%) | Specificity (mm) |", "|---|---:|---:|"]
    for r in results["rows"]:
        if r["status"] != "ok":
            continue
        sp = r["specificity_mm"]
        lines.append(f"| {r['name']} | {fmt_num(r['accuracy'])} | {fmt_num(sp['mean'])} ± {fmt_num(sp['std'])} |")
    lines += render_intervals(results)
    lines += ["", "## More metrics", "",
              "| Method | Samples / item | Best-of-S spec. (mm) | Spec. of the sample mean (mm) | Diversity (mm) | "
              "Accel. (mm/frame²) | Accel. / GT | FD (classifier features) | ms / animation | Sampler | Intensity |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|"]
    for r in results["rows"]:
        if r["status"] != "ok":
            continue
        b = r["specificity_best_of_samples_mm"]
        sm = (r.get("specificity_of_sample_mean_mm") or r["specificity_mm"])["mean"]
        lines.append(f"| {r['name']} | {r['samples_per_item']} | {fmt_num(b['mean'])} | {fmt_num(sm)} | {fmt_num(r['diversity_mm'])} | "
                     f"{fmt_num(r['acceleration_mm'], 4)} | {fmt_num(r['acceleration_ratio'])} | {fmt_num(r['fd'])} | "
                     f"{fmt_num(None if r['seconds_per_animation'] is None else r['seconds_per_animation'] * 1000)} | {r['sampler']} | {r['intensity']} |")
    if results.get("fd_train_vs_test") is not None:
        lines += ["", f"FD reference: training vs held-out ground truth = {fmt_num(results['fd_train_vs_test'])} "
                  "(sampling noise floor of the FD on this test set)."]
    lines += ["", "## Notes", ""]
    for r in results["rows"]:
        if r["status"] == "ok" and r.get("notes"):
            lines.append(f"- **{r['name']}**: {r['notes']}.")
    for s in results.get("skipped", []):
        lines.append(f"- **{s['name']}** skipped: {s['reason']}.")
    lines.append("- Specificity: per generated animation, the mean over frames and vertices of the Euclidean distance "
                 "to the held-out animation of the same subject and expression (mm); mean ± std over generated animations. "
                 "Accuracy: the classifier's accuracy on all generated animations (target = requested expression).")
    anchor = (results.get("config") or {}).get("anchor")
    if anchor is not None:
        lines.append("- Ours rows: neutral anchor " + (
            "on (each take's own output at the neutral signal is subtracted from its frames, so it starts at the "
            "neutral)" if anchor else "off (the sampler's raw output)") + ".")
    lines.append("- Diversity: mean pairwise distance between the samples of one subject + expression. Accel.: mean "
                 "vertex acceleration |x[k+1] - 2x[k] + x[k-1]|; Accel. / GT compares it with the held-out animations'.")
    lines.append("- Spec. of the sample mean: the specificity of the average of an item's S samples (= the specificity "
                 "for deterministic methods). Specificity rewards the conditional mean: for a sampler that draws from "
                 "the true distribution of animations, E|x - y| with x, y independent draws is about √2 times the "
                 "error of the mean, so a faithful generative model scores worse than a good deterministic regressor "
                 "on this metric; the sample mean separates the model's bias from its (intended) variance.")
    if results.get("total_seconds") is not None:
        lines.append(f"- Wall time of this evaluation: {fmt_num(results['total_seconds'] / 60, 1)} min "
                     f"(classifier, every method's generation and scoring{', textures' if results.get('texture') else ''}).")
    if results.get("texture"):
        lines += render_texture_markdown(results["texture"])
    paper = results.get("paper_coma") or {}
    if paper:
        lines += ["", "## Paper (CoMA, Table 1) for reference", "", "| Method | Accuracy (%) | Specificity (mm) |", "|---|---:|---:|"]
        for name, v in paper.items():
            lines.append(f"| {name} | {fmt_num(v['accuracy'])} | {fmt_num(v['specificity_mm'])} |")
    figs = results.get("figures") or {}
    if figs:
        lines += ["", "## Figures", ""]
        for title, fname in figs.items():
            lines.append(f"![{title}]({fname})")
            lines.append("")
    lines.append("")
    return "\n".join(lines)


def _ci(ci) -> str:
    return f"[{fmt_num(ci[0])}, {fmt_num(ci[1])}]" if ci else "—"


def _ratio(r) -> str:
    return f"×{fmt_num(r['ratio'], 3)} [{fmt_num(r['ci95'][0], 3)}, {fmt_num(r['ci95'][1], 3)}]" if r else "—"


def render_intervals(results: dict) -> list[str]:
    """The "Intervals and the simplest baseline" section: bootstrap 95% intervals over held-out
    animations and paired ratios to per-class mean interpolation."""
    rows = [r for r in results["rows"] if r["status"] == "ok"]
    if not any(r.get("specificity_mm", {}).get("ci95") for r in rows):
        return []
    sp = results.get("gt_spread_mm") or {}
    lines = ["", "## Intervals and the simplest baseline", "",
             "Bootstrap 95% intervals over the held-out animations (2,000 resamples); ratios to per-class mean "
             "interpolation are paired (same animations, same resamples): an interval that holds 1 is a tie.", "",
             "| Method | Accuracy (%) | Specificity (mm) | Spec. / mean interp. | Spec. of the sample mean (mm) | "
             "Sample mean / mean interp. | Diversity / GT spread |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        s = r["specificity_mm"]
        sm = r.get("specificity_of_sample_mean_mm") or s
        lines.append(f"| {r['name']} | {fmt_num(r['accuracy'])} {_ci(r.get('accuracy_ci95'))} | "
                     f"{fmt_num(s['mean'])} {_ci(s.get('ci95'))} | {_ratio(r.get('specificity_over_mean_interpolation'))} | "
                     f"{fmt_num(sm['mean'])} {_ci(sm.get('ci95'))} | {_ratio(r.get('sample_mean_over_mean_interpolation'))} | "
                     f"{fmt_num(r.get('diversity_over_gt_spread'))} |")
    if sp:
        lines += ["", f"Ground truth's spread around its class's training mean: {fmt_num(sp.get('mean'))} mm "
                  f"{_ci(sp.get('ci95'))} (diversity is compared with it: a sampler as varied as real performances "
                  "has a diversity near √2 times that spread)."]
    subj = results.get("over_subjects")
    if subj and subj.get("rows"):
        names = subj["subjects"]
        lines += ["", "### Over subjects", "",
                  f"The same paired ratios with their intervals over the {len(names)} held-out *subjects* (a cluster "
                  "bootstrap: a subject's animations are not independent draws), and per subject. Subjects differ far "
                  "more than animations do: a restrained held-out subject rewards a restrained method, an expressive "
                  "one punishes it, so an interval over animations alone can make a tie look like a win.", "",
                  "| Method | Spec. / mean interp. | Sample mean / mean interp. | "
                  + " | ".join(f"{n} (spec. ratio)" for n in names) + " |",
                  "|---|---:|---:|" + "---:|" * len(names),
                  "| Mean interpolation (mm) | | | " + " | ".join(fmt_num(subj["mean_interpolation_mm"][n]) for n in names) + " |"]
        for key, g in subj["rows"].items():
            lines.append(f"| {g['name']} | {_ratio(g.get('specificity_over_mean_interpolation'))} | "
                         f"{_ratio(g.get('sample_mean_over_mean_interpolation'))} | "
                         + " | ".join(f"×{fmt_num(g['per_subject'][n], 3)}" for n in names) + " |")
    gap = results.get("training_subjects")
    if gap:
        lines += ["", "### Training subjects vs held-out subjects", "",
                  f"The same rows on {gap['animations']} animations of {len(gap['subjects'])} *training* subjects "
                  f"({', '.join(gap['subjects'])}); a model that generalises keeps the ratio near the mean "
                  "interpolation's. These are other subjects' animations than the held-out ones, so with a few "
                  "subjects a side the ratio also shows which were drawn; across cross-validation folds "
                  "`benchmarks/bench_crossval.py --matched` measures it on the same performances, each scored "
                  "by a model that trained on it and by one that did not.", "", "| Method | Training subjects (mm) | Held-out (mm) | Held-out / training |",
                  "|---|---:|---:|---:|"]
        for key, g in gap["rows"].items():
            lines.append(f"| {g['name']} | {fmt_num(g['train_mm'])} {_ci(g.get('train_ci95'))} | {fmt_num(g['heldout_mm'])} | "
                         f"{fmt_num(g['ratio'], 3)} |")
    floor = results.get("noise_floor_mm")
    if floor:
        lines += ["", f"Noise floor of this data (`benchmarks/bench_noise_floor.py`): {fmt_num(floor)} mm."]
    return lines


def render_texture_markdown(tx: dict) -> list[str]:
    """The "Textured faces" section (lines) from the report's ``texture`` dict."""
    def flick(v):
        return fmt_num(None if v is None else v * 255.0, 3)

    steps = f"-{tx['steps']}" if tx.get("sampler") in ("ddim", "dpm++2m", "dpm++2m-sde", "unipc") else ""
    lines = ["", "## Textured faces", "",
             f"Texture model `{tx['checkpoint']}` ({tx['texture_size']}x{tx['texture_size']} UV textures) on "
             f"{tx['test_animations']} held-out animations of {', '.join(tx['test_subjects'])} ({tx['frames']} frames; "
             f"{tx['samples_per_item']} sample(s) per animation, from the ground truth's neutral texture and expression "
             f"signal). Sampler: {tx['sampler']}{steps} with consistent noise (t_s = {tx['branch_step']}"
             f"{'' if tx.get('anchor') is None else ', neutral anchor ' + ('on' if tx['anchor'] else 'off')}), seed "
             f"{tx['seed']}; {fmt_num(tx['seconds_per_animation'])} s per animation, "
             f"{fmt_num(tx['total_seconds'], 1)} s in all. Measured on the {tx['mask']}.", "",
             "| Textures | PSNR (dB) | Apex PSNR, dynamic texels (dB) | Flicker (levels/frame) | Flicker / GT |",
             "|---|---:|---:|---:|---:|"]
    ae, cp = tx["autoencoder_ceiling"], tx["neutral_copy"]
    refs = [("Autoencoder reconstruction (ceiling)", ae)]
    if tx.get("neutral_copy_autoencoded"):
        refs.append(("Neutral copy through the autoencoder (no change)", tx["neutral_copy_autoencoded"]))
    refs.append(("Neutral copy (exact, no change)", cp))
    rows = [("Texture LDM", tx["psnr_db"], tx["psnr_dynamic_db"], tx["flicker"], tx["flicker_ratio"])]
    rows += [(n, r["psnr_db"], r["psnr_dynamic_db"], r.get("flicker"), r["flicker_ratio"]) for n, r in refs]
    rows.append(("Ground truth", None, None, tx["flicker_gt"], 1.0))
    for name, psnr, dyn, fl, ratio in rows:
        ps = "—" if psnr is None else f"{fmt_num(psnr['mean'])} ± {fmt_num(psnr['std'])}"
        lines.append(f"| {name} | {ps} | {fmt_num(dyn)} | {flick(fl)} | {fmt_num(ratio)} |")
    lines += ["", "PSNR per frame (dB, mean over animations):", "",
              "| Frame | " + " | ".join(str(k + 1) for k in range(len(tx["psnr_per_frame_db"]))) + " |",
              "|---|" + "---:|" * len(tx["psnr_per_frame_db"]),
              "| Texture LDM | " + " | ".join(fmt_num(v, 1) for v in tx["psnr_per_frame_db"]) + " |",
              "| Autoencoder | " + " | ".join(fmt_num(v, 1) for v in ae["psnr_per_frame_db"]) + " |",
              "", "- PSNR: per generated animation the mean over frames 2..K (data range 1; frame 1 is the given "
              "neutral texture, in every row); mean ± std over animations. "
              "Flicker: mean absolute frame-to-frame change (8-bit levels per texel and frame); Flicker / GT: against "
              "the held-out ground truth's (1 = as much temporal change as the real sequence, ≪ 1 frozen, ≫ 1 "
              "flickering). Dynamic texels: where the ground truth's last frame differs from its first by > 8 levels; "
              f"change correlation (cosine of last - first frame with the ground truth's there): "
              f"{fmt_num(tx.get('change_corr'), 3)}.",
              "- The whole-face PSNR is bounded by the autoencoder (every generated frame is decoded from a latent) "
              "and most texels do not change, so the exact neutral copy scores highest there (identical frames count "
              "as 100 dB); the apex PSNR on the dynamic texels and the comparison with the neutral copy through the "
              "autoencoder show how much of the expression-dependent change the model reproduces."]
    return lines


def _savefig(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")


def _plot_per_frame(results: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for r in results["rows"]:
        if r["status"] != "ok" or r["key"] == "gt":
            continue
        ax.plot(np.arange(1, len(r["per_frame_mm"]) + 1), r["per_frame_mm"], label=r["name"], lw=1.8)
    ax.set_xlabel("frame")
    ax.set_ylabel("mean vertex error (mm)")
    ax.set_title("Per-frame specificity")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _savefig(fig, path)
    plt.close(fig)


def _plot_confusions(results: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in results["rows"] if r["status"] == "ok"]
    classes = results["dataset"]["classes"]
    cols = min(3, len(rows))
    nr = math.ceil(len(rows) / cols)
    size = 1.6 + 0.32 * len(classes)
    fig, axes = plt.subplots(nr, cols, figsize=(size * cols, size * nr), squeeze=False)
    for ax in axes.ravel()[len(rows):]:
        ax.axis("off")
    for ax, r in zip(axes.ravel(), rows):
        cm = np.asarray(r["confusion"], dtype=np.float64)
        norm = cm / np.maximum(cm.sum(1, keepdims=True), 1)
        ax.imshow(norm, vmin=0, vmax=1, cmap="Blues")
        ax.set_title(f"{r['name']} ({fmt_num(r['accuracy'])} %)", fontsize=9)
        ax.set_xticks(range(len(classes)))
        ax.set_yticks(range(len(classes)))
        ax.set_xticklabels(classes, rotation=90, fontsize=6)
        ax.set_yticklabels(classes, fontsize=6)
        ax.set_xlabel("predicted", fontsize=7)
        ax.set_ylabel("target", fontsize=7)
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)


def _plot_heatmaps(results: dict, arrays: dict, faces, mean_mesh, path: Path, size: int = 200) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from ..export.render import camera_for, colormap_values, render_meshes

    keys = [r["key"] for r in results["rows"] if r["status"] == "ok" and r["key"] != "gt"]
    names = {r["key"]: r["name"] for r in results["rows"]}
    if not keys:
        return
    ex_meshes = np.asarray(arrays["example_meshes"])
    ex_labels = arrays["example_labels"]
    cols = ["mean over test"] + [f"{lab} (item {a})" for lab, a in zip(ex_labels, arrays["example_items"])]
    allv = np.concatenate([np.asarray(arrays["final_vertex_mm"][k]).ravel() for k in keys]
                          + [np.asarray(arrays["examples_mm"][k]).ravel() for k in keys])
    vmax = float(np.percentile(allv, 99)) if allv.size else 1.0
    vmax = vmax if vmax > 0 else 1.0
    cam = camera_for(np.asarray(mean_mesh))
    fig, axes = plt.subplots(len(keys), len(cols), figsize=(2.2 * len(cols) + 0.8, 2.3 * len(keys)), squeeze=False)
    for i, key in enumerate(keys):
        values = [arrays["final_vertex_mm"][key]] + list(arrays["examples_mm"][key])
        meshes = np.concatenate([np.asarray(mean_mesh)[None], ex_meshes])
        colors = np.stack([colormap_values(v, 0.0, vmax, cmap="inferno") for v in values])
        imgs = render_meshes(meshes, faces, size=size, camera=cam, vertex_colors=colors)
        for j in range(len(cols)):
            ax = axes[i, j]
            ax.imshow(imgs[j])
            ax.set_xticks([]); ax.set_yticks([])
            if i == 0:
                ax.set_title(cols[j], fontsize=8)
            if j == 0:
                ax.set_ylabel(names[key], fontsize=9)
    sm = plt.cm.ScalarMappable(cmap="inferno", norm=plt.Normalize(0, vmax))
    fig.colorbar(sm, ax=axes.ravel().tolist(), shrink=0.8, label="final-frame vertex error (mm)")
    _savefig(fig, path)
    plt.close(fig)


def write_report(results: dict, arrays: dict | None, out_dir, faces=None, mean_mesh=None) -> dict:
    """Write figures, ``report.json`` and ``report.md`` (from the JSON) into ``out_dir``.

    faces int [F,3] and mean_mesh float [N,3] (metres) are needed for the heat maps (skipped if
    missing). Returns the results dict as written (with ``figures``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figs = {}
    _plot_per_frame(results, out / "per_frame_specificity.png")
    figs["Per-frame specificity (Fig. 4)"] = "per_frame_specificity.png"
    _plot_confusions(results, out / "confusion_matrices.png")
    figs["Confusion matrices"] = "confusion_matrices.png"
    if arrays is not None and faces is not None and mean_mesh is not None:
        _plot_heatmaps(results, arrays, faces, mean_mesh, out / "heatmaps.png")
        if (out / "heatmaps.png").exists():
            figs["Final-frame per-vertex error (Fig. 5)"] = "heatmaps.png"
    results = dict(results)
    results["figures"] = figs
    write_json_atomic(out / "report.json", results)
    # the Markdown is rendered from the JSON as written (round-tripped), so they agree
    written = json.loads((out / "report.json").read_text())
    write_text_atomic(out / "report.md", render_markdown(written))
    return written
