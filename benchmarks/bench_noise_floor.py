"""Benchmark: how low can specificity go on the synthetic data? (reference numbers for the report)

The synthetic captures carry 0.1 mm (std, smoothed) vertex noise per frame. A model can at best
predict the noise-free animation, so the specificity of the *noise-free* held-out animation
against the captured one is a floor no method can beat on average. Write the same dataset twice,
with and without the noise (identical otherwise: the noise is drawn last), prepare both, and run

    animateme data synth --out data/synth_clean --noise-mm 0
    animateme data prepare data/synth_clean --out data/prepared_clean.npz
    python benchmarks/bench_noise_floor.py --data data/prepared.npz --clean data/prepared_clean.npz

It prints, over the held-out animations (mm, the report's specificity):

- the noise floor: noise-free vs captured held-out animation;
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="prepared dataset of the captured (noisy) data")
    ap.add_argument("--clean", required=True, help="the same dataset prepared from noise-free captures")
    args = ap.parse_args(argv)
    noisy, clean = PreparedDataset.load(args.data), PreparedDataset.load(args.clean)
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
