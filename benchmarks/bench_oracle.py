"""Benchmark: how much can any model learn from the neutral face? (issue #13)

A model that animates an unseen face has two things to go on: the expression (class, progression,
intensity) and the neutral mesh. Per-class mean interpolation uses the first alone. To beat it
on average, a model must predict from the neutral how this face performs. This benchmark measures
the ceiling of that on a synthetic dataset, where the generator is known:

for every held-out subject it synthesises ``--clones`` subjects with the same face (shape, hence
neutral, anatomy-linked gains and surface normals) and everything the generator draws
independently of the face redrawn (style, extremeness, per-subject variation, performances;
:func:`animateme.data.synthetic.identity_clones`), prepares them exactly as the dataset was
prepared, and takes their mean deformation per expression: the **oracle** E[deformation | neutral,
expression], the best prediction of the held-out animation that any model can make from what it
is given (up to the clones' own sampling noise, about 1 / clones of the spread). The held-out
subject itself is synthesised and prepared beside its clones, and its distance to its own
animation in ``--data`` is printed: the preparation's share of the oracle's error (the alignment
is fitted per dataset), ideally near 0. Its specificity
against the real held-out animations, beside per-class mean interpolation's, with a bootstrap 95%
interval on the paired ratio, says how much the neutral is worth:

- oracle ratio well below 1: the neutral carries how the face moves; a model can beat the mean;
- oracle ratio about 1: it carries nothing usable; the sample mean of a well-calibrated model can
  only tie with mean interpolation, its temperature-1 takes are about sqrt(2) times worse (a take
  and the held-out animation are two independent draws), and a score below the mean's comes from
  under-expression (the shrunk rows).

    python benchmarks/bench_oracle.py --synth data/synth --data data/prepared.npz [--clones 16]
        [--work /tmp/oracle] [--threads 1]

``--synth`` is the folder `animateme data synth` wrote (its meta.json gives the seed, size and
variation), ``--data`` the `animateme data prepare` output of it (its held-out split and its
preparation settings are reused).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def spec_mm(gen: np.ndarray, gt: np.ndarray) -> float:
    return float(np.linalg.norm(gen - gt, axis=-1).mean() * 1e3)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--synth", required=True, help="the `animateme data synth` folder")
    ap.add_argument("--data", required=True, help="its `animateme data prepare` output (.npz)")
    ap.add_argument("--clones", type=int, default=16)
    ap.add_argument("--work", default=None, help="folder for the clones (default: a temporary one)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(max(1, a.threads))
    from animateme.data import synthetic as S
    from animateme.data.prepare import PrepareConfig, PreparedDataset, prepare_path
    from animateme.evaluate.run import bootstrap_ci, paired_ratio

    meta = json.loads((Path(a.synth) / "meta.json").read_text("utf-8"))
    cfg = meta["config"]
    ds = PreparedDataset.load(a.data)
    by_name = {s["name"]: s["index"] for s in meta["subjects"]}
    test_subjects = sorted({int(s) for s in np.asarray(ds.subject)[np.asarray(ds.is_test)]})
    t0 = time.perf_counter()
    clones = []
    for s in test_subjects:
        ident = S._identity(int(meta["seed"]), S._STREAM_DATASET, int(by_name[ds.subjects[s]]), cfg["variation"])
        assert ident.name == ds.subjects[s], (ident.name, ds.subjects[s])
        clones += S.identity_clones(ident, a.clones) + [ident]  # the subject itself: the pipeline check
    work = Path(a.work) if a.work else Path(tempfile.mkdtemp(prefix="animateme-oracle-"))
    S.synthesize_dataset(work / "synth", subjects=len(clones), seed=int(meta["seed"]), vertices=int(cfg["vertices"]),
                         head_motion=bool(cfg["head_motion"]), expressions=cfg["expressions"],
                         noise_mm=float(cfg["noise_mm"]), frames=cfg["frames"], rot_deg=float(cfg["rot_deg"]),
                         trans_mm=float(cfg["trans_mm"]), variation=cfg["variation"], identities=clones)
    pjson = json.loads(Path(str(a.data) + ".json").read_text("utf-8"))["config"] \
        if Path(str(a.data) + ".json").is_file() else {}
    pcfg = PrepareConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in pjson.items()
                            if k in PrepareConfig.__dataclass_fields__ and k not in ("test_subjects",)})
    cl = prepare_path(work / "synth", work / "prepared.npz", pcfg, cache=False)
    t_synth = time.perf_counter() - t0
    assert list(cl.classes) == list(ds.classes)
    cname = [cl.subjects[s] for s in np.asarray(cl.subject)]
    D = np.asarray(ds.deformations)
    lab, te = np.asarray(ds.label), np.asarray(ds.is_test)
    sub = np.asarray(ds.subject)
    cD, clab = np.asarray(cl.deformations), np.asarray(cl.label)
    rows = {"mean": [], "oracle": [], "shrunk": [], "oracle_shrunk": [], "self": []}
    for i in np.where(te)[0]:
        gt = D[i]
        mean = D[(~te) & (lab == lab[i])].mean(0)
        idx = by_name[ds.subjects[sub[i]]]
        sel = [b for b in range(len(clab)) if clab[b] == lab[i] and cname[b].startswith(f"Clone_{idx:03d}_")]
        orc = cD[sel].mean(0)
        own = [b for b in range(len(clab)) if clab[b] == lab[i] and cname[b] == ds.subjects[sub[i]]]
        rows["self"].append(spec_mm(cD[own[0]], gt) if own else float("nan"))
        rows["mean"].append(spec_mm(mean, gt))
        rows["oracle"].append(spec_mm(orc, gt))
        rows["shrunk"].append(spec_mm(0.75 * mean, gt))
        rows["oracle_shrunk"].append(spec_mm(0.75 * orc, gt))
    ref = rows["mean"]
    print(f"{len(ref)} held-out animations of {len(test_subjects)} subjects, {a.clones} clones each "
          f"(synthesised and prepared in {t_synth:.0f} s)")
    labels = {"mean": "per-class mean interpolation", "oracle": "oracle E[d | neutral, expression]",
              "shrunk": "0.75 x mean interpolation", "oracle_shrunk": "0.75 x oracle",
              "self": "the subject re-prepared with its clones"}
    out = {}
    for k, v in rows.items():
        lo, hi = bootstrap_ci(v)
        r = paired_ratio(v, ref)
        out[k] = {"mm": float(np.mean(v)), "ci95": [lo, hi], "ratio": r}
        rr = "" if k == "mean" else f"  ×{r['ratio']:.3f} [{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}]"
        print(f"  {labels[k]:<36} {np.mean(v):.3f} [{lo:.3f}, {hi:.3f}] mm{rr}")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
