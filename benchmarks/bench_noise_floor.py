"""Benchmark: how low can specificity go on the synthetic data? (reference numbers for the report)

The synthetic captures carry 0.1 mm (std, smoothed) vertex noise per frame. A model can at best
predict the noise-free animation, so the specificity of the *noise-free* held-out animation
against the captured one is a floor no method can beat on average. Write the same dataset twice,
with and without the noise (identical otherwise: the noise is drawn last), prepare both, and run

    animateme data synth --out data/synth_clean --noise-mm 0
    animateme data prepare data/synth_clean --out data/prepared_clean.npz
    python benchmarks/bench_noise_floor.py --data data/prepared.npz --clean data/prepared_clean.npz \
        --raw data/synth --raw-clean data/synth_clean

It prints, over the held-out animations (mm, the report's specificity):

- the noise floor: noise-free vs captured held-out animation. With ``--raw/--raw-clean`` the
  noise-free capture is cut and resampled at the *captured* animation's own apex, frame times
  and neutral hold (what a method that knew the motion exactly would produce: the floor is then
  the registration noise alone); without them each is prepared on its own, so the floor also
  holds the differences in apex cut and frame selection that the noise causes;
- the per-frame floor at the first, middle and last frame;
- for reference, the spread between subjects: another test subject's noise-free deformations of
  the same expression against this subject's captured ones (what copying a different performer's
  take would score: timing, amplitude and style all differ).
"""
from __future__ import annotations

import argparse

import numpy as np

from animateme.data.prepare import PreparedDataset


def spec_mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-frame mean vertex distance (mm) between two [K,N,3] deformation sequences."""
    return np.linalg.norm(a - b, axis=-1).mean(-1) * 1e3


def same_cut_floor(noisy: PreparedDataset, raw_dir: str, clean_dir: str) -> None:
    """Floor with the noise-free capture cut at the captured one's apex / times / hold."""
    from animateme.data.align import align_sequence
    from animateme.data.coma import read_dataset
    from animateme.data.prepare import prepare_sequence, resample_at

    cfg = noisy.config
    raw, raw_c = read_dataset(raw_dir), read_dataset(clean_dir)
    seqs = {(q.subject, q.expression): q.frames for q in raw.sequences}
    seqs_c = {(q.subject, q.expression): q.frames for q in raw_c.sequences}
    vals, curves = [], []
    for a in noisy.test_indices:
        key = (noisy.subjects[noisy.subject[a]], noisy.classes[noisy.label[a]])
        ps = prepare_sequence(seqs[key], cfg, name="/".join(key))
        xc = np.asarray(seqs_c[key], dtype=np.float64)
        if cfg.align:
            xc = align_sequence(xc, iterations=cfg.align_iterations, static_fraction=cfg.static_fraction).aligned
        sub = np.asarray(xc[: ps.apex_frame + 1], dtype=np.float64)
        dc = resample_at(sub, ps.times) - sub[: ps.hold].mean(0)
        dc[0] = 0.0
        pf = spec_mm(dc, ps.deformations)
        vals.append(pf.mean())
        curves.append(pf)
    curves = np.stack(curves)
    k = curves.shape[1]
    print(f"noise floor, same cut (noise-free at the captured animation's apex, frame times and hold): "
          f"{np.mean(vals):.3f} ± {np.std(vals):.3f} mm (frame {k // 2} {curves[:, k // 2].mean():.3f}, "
          f"frame {k - 1} {curves[:, -1].mean():.3f}; {len(vals)} held-out animations)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="prepared dataset of the captured (noisy) data")
    ap.add_argument("--clean", required=True, help="the same dataset prepared from noise-free captures")
    ap.add_argument("--raw", help="the captured CoMA-layout folder (for the same-cut floor)")
    ap.add_argument("--raw-clean", help="the noise-free CoMA-layout folder")
    args = ap.parse_args(argv)
    noisy, clean = PreparedDataset.load(args.data), PreparedDataset.load(args.clean)
    if args.raw and args.raw_clean:
        same_cut_floor(noisy, args.raw, args.raw_clean)
    key = lambda ds, a: (ds.subjects[ds.subject[a]], ds.classes[ds.label[a]])  # noqa: E731
    cidx = {key(clean, a): a for a in range(len(clean.label))}
    floors, curves, missing = [], [], 0
    for a in noisy.test_indices:
        c = cidx.get(key(noisy, int(a)))
        if c is None:
            missing += 1
            continue
        pf = spec_mm(clean.deformations[c], noisy.deformations[a])
        floors.append(pf.mean())
        curves.append(pf)
    curves = np.stack(curves)
    k = curves.shape[1]
    print(f"held-out animations: {len(floors)} (unmatched {missing})")
    print(f"noise floor (noise-free vs captured): {np.mean(floors):.3f} ± {np.std(floors):.3f} mm "
          f"(frame 0 {curves[:, 0].mean():.3f}, frame {k // 2} {curves[:, k // 2].mean():.3f}, "
          f"frame {k - 1} {curves[:, -1].mean():.3f})")
    # between-subject spread of one expression (same class, other test subject, noise-free)
    test_subj = sorted({int(clean.subject[a]) for a in clean.test_indices})
    cross = []
    for a in noisy.test_indices:
        s, lab = int(noisy.subject[a]), int(noisy.label[a])
        for s2 in test_subj:
            name2 = clean.subjects[s2]
            if name2 == noisy.subjects[s]:
                continue
            c2 = cidx.get((name2, noisy.classes[lab]))
            if c2 is not None:
                cross.append(spec_mm(clean.deformations[c2], noisy.deformations[a]).mean())
    if cross:
        print(f"another test subject's noise-free animation of the same expression: {np.mean(cross):.3f} mm "
              "(no rescaling; timing and style differ)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
