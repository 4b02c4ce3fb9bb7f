"""``animateme evaluate`` as one function: classifier, methods, protocol, report."""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, fields, replace as dc_replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..errors import AnimateMeError
from .classifier import ClassifierConfig, load_classifier, save_classifier, train_classifier
from ..data.prepare import as_dataset
from .methods import METHOD_NAMES, Method, from_baseline, ours_method
from .report import write_report
from .run import balanced_items, run_evaluation

__all__ = ["evaluate", "EvalSettings", "DEFAULT_METHODS", "parse_methods", "parse_baseline_ckpts"]

DEFAULT_METHODS = ("ours-extreme", "ours-varying", "ours-mean-signal", "ours-local", "lstm", "mo3dgan", "mean")


def parse_methods(text: str | Sequence[str] | None) -> list[str]:
    """"a,b,c" -> ["a","b","c"], validated against the known method keys."""
    if text is None:
        return list(DEFAULT_METHODS)
    items = [t.strip().lower() for t in (text.split(",") if isinstance(text, str) else text) if t.strip()]
    bad = [t for t in items if t not in METHOD_NAMES]
    if bad or not items:
        raise AnimateMeError(f"--methods: expected a comma list of {', '.join(DEFAULT_METHODS)}, found {text!r}")
    return list(dict.fromkeys(items))


def parse_baseline_ckpts(text: str | dict | None) -> dict[str, str]:
    """"lstm=PATH,mo3dgan=PATH" -> {"lstm": PATH, ...}."""
    if text is None or text == "":
        return {}
    if isinstance(text, dict):
        return dict(text)
    out = {}
    for part in text.split(","):
        if "=" not in part:
            raise AnimateMeError(f"--baseline-ckpt: expected KIND=PATH[,KIND=PATH], found {part!r}")
        k, v = part.split("=", 1)
        k = k.strip().lower()
        if k not in ("lstm", "mo3dgan", "mean"):
            raise AnimateMeError(f"--baseline-ckpt: expected kind lstm|mo3dgan|mean, found {k!r}")
        out[k] = v.strip()
    return out


def _check_baseline(b, data, path) -> None:
    if list(b.classes) != list(data.classes):
        raise AnimateMeError(f"{path}: expected classes {data.classes}, found {list(b.classes)}")
    if int(b.frames) != data.num_frames or int(b.num_vertices) != data.num_vertices:
        raise AnimateMeError(f"{path}: expected {data.num_frames} frames x {data.num_vertices} vertices, "
                             f"found {b.frames} x {b.num_vertices}")


def _training_gap(data, methods, clf, samples, seed, results) -> dict | None:
    """Score the Ours rows and mean interpolation on as many training animations as held-out ones
    were scored, spread over every training subject and expression (:func:`balanced_items`).
    (Until session 20 these were all the animations of the first few training subjects, as many
    subjects as held out: which subjects those are moves the gap as much as the model does,
    docs/NOTES.md, session 19.)"""

    n_held = int(results["dataset"]["test_animations"])
    items = balanced_items(data.train_indices, data.label, data.subject, n_held)
    train_subj = sorted({int(data.subject[a]) for a in items})
    keep = [m for m in methods if m.key.startswith("ours") or m.key == "mean"]
    if not keep or items.size == 0:
        return None
    view = data.view(test_indices=items)
    res, _ = run_evaluation(view, keep, clf, samples=samples, seed=seed)
    held = {r["key"]: r for r in results["rows"]}
    out = {"subjects": [data.subjects[s] for s in train_subj], "animations": int(res["dataset"]["test_animations"]),
           "rows": {}}
    for r in res["rows"][1:]:
        h = held.get(r["key"])
        if h is None:
            continue
        tm, hm = r["specificity_mm"]["mean"], h["specificity_mm"]["mean"]
        out["rows"][r["key"]] = {"name": r["name"], "train_mm": tm, "train_ci95": r["specificity_mm"].get("ci95"),
                                 "heldout_mm": hm, "ratio": hm / tm if tm > 0 else None}
    return out


@dataclass(frozen=True)
class EvalSettings:
    """The options of :func:`evaluate` (see its docstring), one object: build it once and pass
    ``settings=``, or pass the same names as keywords."""

    methods: str | Sequence[str] | None = None
    baseline_ckpts: str | dict | None = None
    samples: int = 50
    sampler: str = "dpm++2m-sde"
    steps: int | None = None
    seed: int = 0
    classifier_config: ClassifierConfig | None = None
    train_baselines: bool = False
    baseline_steps: int | None = None
    max_items: int | None = None
    device: str | None = None
    landmarks: Sequence[int] | None = None
    texture_ckpt: str | None = None
    texture_data: str | None = None
    texture_samples: int = 1
    texture_sampler: str | None = None
    texture_steps: int | None = None
    texture_max_items: int | None = None
    temperature: float = 1.0
    extra_temperatures: Sequence[float] = ()
    branch_step: int | None = None
    anchor: bool = True
    training_gap: bool = True
    noise_floor_mm: float | None = None
    vary: float = 1.0


_SETTING_NAMES = tuple(f.name for f in fields(EvalSettings))


def evaluate(data, out, ckpt=None, local_ckpt=None, *, settings: EvalSettings | None = None, classifier=None,
             extra_methods: Sequence[Method] = (), progress: Callable[[str, int, int], None] | None = None,
             **options) -> dict:
    """Run the full evaluation and write ``out/report.{md,json}``, figures and the classifier.

    data: a PreparedDataset or a path to one. ckpt / local_ckpt: "ours" checkpoints (global /
    ``--scaling local``). methods: keys (default all). baseline_ckpts: {kind: path}; missing
    baselines are trained into ``out/baselines/<kind>`` when ``train_baselines`` (``baseline_steps``
    per stage), else their rows are skipped with a note — except ``mean``, which is fitted on the
    fly. landmarks: vertex indices for a MO3DGAN trained here. classifier: a saved classifier path to reuse (else trained with ``classifier_config``).
    extra_methods: further :class:`Method` objects (any callable plugs in).
    texture_ckpt: also evaluate this texture model (path, or "shipped" for the packaged one) on the
    held-out animations of ``texture_data`` (a CoMA-layout folder with textures; its own split,
    the geometry one's), ``texture_samples`` per item, ``texture_sampler`` / ``texture_steps``
    (default DDIM 25 steps with consistent noise): the report's ``texture`` section (see
    :func:`animateme.texture.evaluate.evaluate_texture`). temperature: the sampling temperature of
    every "ours" row; extra_temperatures: more Ours-Varying rows at these temperatures (the
    specificity / diversity trade-off); branch_step: t_s of the Ours rows (default None = T);
    anchor: the Ours rows' neutral anchor (:class:`animateme.pipelines.GeometryPipeline`).
    vary: the spread of the ``ours-varied`` row's takes (``generate --vary``; default 1).
    training_gap: also score every Ours row and mean interpolation on as many *training*
    animations as held-out ones were scored, spread over every training subject and expression
    (the report's "training subjects vs held-out" table; a model that memorises its training faces
    shows a larger gap than the average). noise_floor_mm: printed
    beside the table (from ``benchmarks/bench_noise_floor.py``).
    settings: an :class:`EvalSettings`; ``options``: any of its fields as keywords (over
    ``settings``). Returns the results dict.
    """
    unknown = sorted(set(options) - set(_SETTING_NAMES))
    if unknown:
        raise TypeError(f"evaluate() got unexpected keyword argument(s) {unknown}")
    st = dc_replace(settings or EvalSettings(), **options)
    methods, baseline_ckpts, samples, sampler, steps = st.methods, st.baseline_ckpts, st.samples, st.sampler, st.steps
    seed, classifier_config, train_baselines, baseline_steps = (st.seed, st.classifier_config, st.train_baselines,
                                                                st.baseline_steps)
    max_items, device, landmarks, temperature = st.max_items, st.device, st.landmarks, st.temperature
    texture_ckpt, texture_data, texture_samples = st.texture_ckpt, st.texture_data, st.texture_samples
    texture_sampler, texture_steps, texture_max_items = st.texture_sampler, st.texture_steps, st.texture_max_items
    extra_temperatures, branch_step, training_gap = st.extra_temperatures, st.branch_step, st.training_gap
    noise_floor_mm, anchor, vary = st.noise_floor_mm, st.anchor, st.vary
    t_start = time.perf_counter()
    from ..utils import check_output_location, resolve_device

    resolve_device(device)
    check_output_location(out, "--out", folder=True)
    data = as_dataset(data)
    out = Path(out)
    keys = parse_methods(methods)
    bck = parse_baseline_ckpts(baseline_ckpts)
    if samples < 1:
        raise AnimateMeError(f"--samples: expected >= 1, found {samples}")
    if max_items is not None and max_items < 1:
        raise AnimateMeError(f"--max-items: expected >= 1, found {max_items}")
    unused = sorted(set(bck) - set(keys))
    if unused:
        raise AnimateMeError(f"--baseline-ckpt {unused[0]}: expected a method listed in --methods, found it "
                             f"missing from {', '.join(keys)}")
    tex_model = None
    if texture_ckpt is not None or texture_data is not None:
        # checked before the (long) geometry evaluation so bad texture inputs fail fast
        if texture_ckpt is None or texture_data is None:
            raise AnimateMeError("--texture-ckpt / --texture-data: expected both (a texture model and the "
                                 "CoMA-layout folder with textures), found only "
                                 f"{'--texture-ckpt' if texture_ckpt is not None else '--texture-data'}")
        if texture_samples < 1:
            raise AnimateMeError(f"--texture-samples: expected >= 1, found {texture_samples}")
        from ..texture.ldm import load_texture_model

        tex_model = load_texture_model(None if str(texture_ckpt) == "shipped" else texture_ckpt,
                                       device=resolve_device(device))
        if not Path(texture_data).is_dir():
            raise AnimateMeError(f"{texture_data}: expected a CoMA-layout dataset folder with textures, "
                                 "found no such folder")

    # 1. every given input (checkpoints, baselines, a saved classifier) is opened and checked
    # before the slow parts (classifier training, baseline training, sampling)
    from .baselines import fit_mean, load_baseline, train_baseline

    clf = None
    if classifier is not None and not hasattr(classifier, "predict"):
        clf = load_classifier(classifier)
        clf_src = str(classifier)
    elif classifier is not None:
        clf, clf_src = classifier, "given"
    if clf is not None and (clf.num_vertices != data.num_vertices or list(clf.classes) != list(data.classes)):
        raise AnimateMeError(f"{clf_src if clf_src != 'given' else 'classifier'}: expected {data.num_vertices} vertices "
                             f"and classes {data.classes}, found {clf.num_vertices} and {list(clf.classes)}")
    slots: list = []  # per method key: a list of built Methods, or the key of a baseline to train later
    skipped: list[dict] = []
    for key in keys:
        name = METHOD_NAMES[key]
        if key.startswith("ours"):
            path = local_ckpt if key == "ours-local" else ckpt
            if path is None:
                why = ("no --local-ckpt given (a model trained with `--scaling local`)" if key == "ours-local"
                       else "no --ckpt given")
                skipped.append({"key": key, "name": name, "reason": why})
                continue
            ms = [ours_method(path, key, data.classes, sampler=sampler, steps=steps, device=device,
                              temperature=temperature, branch_step=branch_step, anchor=anchor, vary=vary)]
            if key == "ours-varying":
                ms.extend(ours_method(path, f"ours-varying@{tau:g}", data.classes, sampler=sampler, steps=steps,
                                      device=device, temperature=tau, branch_step=branch_step, anchor=anchor)
                          for tau in map(float, extra_temperatures) if tau != float(temperature))
            slots.append(ms)
            continue
        if key in bck:
            b = load_baseline(bck[key], device=device)
            if b.kind != key:
                raise AnimateMeError(f"--baseline-ckpt {key}: expected a {key} checkpoint, found kind {b.kind!r}")
            _check_baseline(b, data, bck[key])
            slots.append([from_baseline(b, key)])
        elif key == "mean":
            slots.append([from_baseline(fit_mean(data), key)])
        elif train_baselines:
            slots.append(key)
        else:
            skipped.append({"key": key, "name": name,
                            "reason": f"no --baseline-ckpt {key}=PATH given (train one with `animateme baseline train {key}`)"})

    # 2. classifier
    out.mkdir(parents=True, exist_ok=True)
    if clf is None:
        cfg = classifier_config or ClassifierConfig(seed=seed)
        clf = train_classifier(data.deformations, data.label, data.train_indices, data.classes, cfg, device=device,
                               progress=(lambda i, t: progress("classifier", i, t)) if progress else None)
        clf_src = "trained"
    save_classifier(clf, out / "classifier.pt")
    clf.cpu()
    tr_pred, _ = clf.predict(data.deformations[data.train_indices])
    clf_info = dict(asdict(clf.config), path="classifier.pt", source=clf_src,
                    pca_dim=int(clf.pca_components.shape[0]),
                    train_accuracy=float((tr_pred == data.label[data.train_indices]).mean() * 100))

    # 3. baselines to train, in --methods order
    built: list[Method] = []
    for slot in slots:
        if isinstance(slot, str):
            key = slot
            kw = {"landmarks": landmarks} if key == "mo3dgan" and landmarks is not None else {}
            p = train_baseline(key, data, out / "baselines" / key, steps=baseline_steps, seed=seed, device=device,
                               progress=(lambda st, i, t, _k=key: progress(f"train {_k}/{st}", i, t)) if progress else None,
                               **kw)
            built.append(from_baseline(load_baseline(p, device=device), key))
        else:
            built.extend(slot)
    built.extend(extra_methods)

    # 4. protocol + report
    results, arrays = run_evaluation(data, built, clf, samples=samples, seed=seed, progress=progress,
                                     max_items=max_items)
    results["skipped"] = skipped
    if noise_floor_mm is not None:
        results["noise_floor_mm"] = float(noise_floor_mm)
    if training_gap:
        results["training_subjects"] = _training_gap(data, built, clf, samples, seed, results)
    results["classifier"] = clf_info
    results["config"] = {"ckpt": None if ckpt is None else str(ckpt), "local_ckpt": None if local_ckpt is None else str(local_ckpt),
                         "methods": keys, "baseline_ckpts": bck, "samples": samples, "sampler": sampler, "steps": steps,
                         "temperature": float(temperature), "branch_step": branch_step, "anchor": bool(anchor), "vary": float(vary), "extra_temperatures": [float(t) for t in extra_temperatures],
                         "seed": seed, "max_items": max_items}
    if tex_model is not None:
        from ..texture.evaluate import DEFAULT_SAMPLER, DEFAULT_STEPS, evaluate_texture

        ts = texture_sampler or DEFAULT_SAMPLER
        results["texture"] = evaluate_texture(
            tex_model, texture_data, samples=texture_samples, sampler=ts,
            steps=(texture_steps or DEFAULT_STEPS) if ts in ("ddim", "dpm++2m", "dpm++2m-sde", "unipc") else None,
            seed=seed, anchor=anchor,
            max_items=texture_max_items, device=device, progress=progress)
        results["texture"]["checkpoint"] = ("animateme_texture.pt (shipped)" if str(texture_ckpt) == "shipped"
                                            else str(texture_ckpt))
    results["total_seconds"] = time.perf_counter() - t_start
    mean_mesh = (data.template.vertices if data.template is not None else data.neutral.mean(0))
    if data.template is not None and np.asarray(mean_mesh).shape[0] != data.num_vertices:
        mean_mesh = data.neutral.mean(0)
    return write_report(results, arrays, out, faces=data.faces, mean_mesh=mean_mesh)
