"""animateme.evaluate: metrics, classifier, protocol, report, CLI — on a tiny 3-class grid "face"."""
from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch

from animateme.errors import AnimateMeError
from animateme.evaluate import metrics as M
from animateme.evaluate.baselines import fit_mean
from animateme.evaluate.classifier import ClassifierConfig, load_classifier, save_classifier, train_classifier
from animateme.evaluate.toy import toy_eval_data
from animateme.evaluate.methods import Method, from_baseline
from animateme.evaluate.report import fmt_num, render_markdown, write_report
from animateme.evaluate.run import run_evaluation

FAST_CLF = ClassifierConfig(pca_dim=16, hidden=32, fc_hidden=32, steps=250, batch_size=16, lr=5e-3, seed=0)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def data():
    return toy_eval_data(seed=0)


@pytest.fixture(scope="module")
def clf(data):
    return train_classifier(data.deformations, data.label, data.train_indices, data.classes, FAST_CLF)


def _oracle(data):
    """A method that returns the held-out ground truth of the requested (subject, label)."""
    def fn(neutral, label, progression, intensity, n, seed):
        for a in data.test_indices:
            if data.label[a] == label and np.array_equal(data.neutral[a], neutral) and \
                    np.array_equal(data.progression[a], progression):
                return np.repeat(data.deformations[a][None], n, 0)
        raise AssertionError("no such test item")
    return Method("oracle", "Oracle", fn, stochastic=False)


def _wrong_class(data):
    """Outputs a training animation of ANOTHER class (label + 1)."""
    def fn(neutral, label, progression, intensity, n, seed):
        other = (label + 1) % data.num_classes
        a = data.train_indices[data.label[data.train_indices] == other][seed % 3]
        return np.repeat(data.deformations[a][None], n, 0)
    return Method("wrong", "Wrong class", fn, stochastic=False)


def _noisy(data, sigma=0.001):
    """Stochastic: the ground truth plus Gaussian noise of ``sigma`` metres per coordinate."""
    base = _oracle(data).fn

    def fn(neutral, label, progression, intensity, n, seed):
        r = np.random.default_rng(seed)
        gt = base(neutral, label, progression, intensity, 1, seed)
        return (gt + sigma * r.standard_normal((n,) + gt.shape[1:])).astype(np.float32)
    return Method("noisy", "Noisy GT", fn, stochastic=True, intensity="varying")


# ------------------------------------------------------------------------------------ metrics
def test_metrics_known_values():
    rng = np.random.default_rng(0)
    gt = rng.standard_normal((6, 20, 3)).astype(np.float32) * 0.01
    assert np.all(M.per_frame_error(gt, gt) == 0)
    shifted = gt + np.array([0.001, 0, 0], np.float32)  # 1 mm in x
    assert np.allclose(M.per_frame_error(shifted, gt), 1.0, atol=1e-4)
    pv = M.per_vertex_error(np.stack([shifted, gt + np.array([0, 0.003, 0], np.float32)]), gt)
    assert pv.shape == (20,) and np.allclose(pv, 2.0, atol=1e-4)  # mean of 1 mm and 3 mm
    # two samples 2 mm apart -> diversity 2 mm; one sample -> 0
    assert M.diversity(np.stack([gt, gt + np.array([0, 0, 0.002], np.float32)])) == pytest.approx(2.0, abs=1e-4)
    assert M.diversity(gt[None]) == 0.0
    many = gt[None] + 0.001 * rng.standard_normal((30, 6, 20, 3)).astype(np.float32)
    exact = M.diversity(many, max_pairs=None)  # 435 pairs; the default estimate uses 128 of them
    assert exact == pytest.approx(np.sqrt(2) * 1.596, rel=0.05) and M.diversity(many) == pytest.approx(exact, rel=0.02)
    # uniform motion has zero acceleration; x_k = k^2 * 1 mm has |a| = 2 mm/frame^2
    lin = np.arange(6)[:, None, None] * np.ones((1, 20, 3)) * 0.001
    assert M.mean_acceleration(lin) == pytest.approx(0.0, abs=1e-5)
    quad = (np.arange(6) ** 2)[:, None, None] * np.array([0.001, 0, 0])[None, None] * np.ones((1, 20, 1))
    assert M.mean_acceleration(quad) == pytest.approx(2.0, abs=1e-6)
    f = rng.standard_normal((200, 4))
    assert M.frechet_distance(f, f) == pytest.approx(0.0, abs=1e-6)
    assert M.frechet_distance(f, f + 1.0) == pytest.approx(4.0, abs=1e-6)  # |mu shift|^2 = 4 * 1
    from scipy import linalg

    g = rng.standard_normal((150, 4)) @ np.diag([1.0, 2.0, 0.5, 3.0]) + 0.3
    ca, cg = np.cov(f, rowvar=False), np.cov(g, rowvar=False)
    ref = ((f.mean(0) - g.mean(0)) ** 2).sum() + np.trace(ca + cg - 2 * np.real(linalg.sqrtm(ca @ cg)))
    assert M.frechet_distance(f, g) == pytest.approx(ref, rel=1e-8)
    assert M.frechet_distance(f[:3], g[:3]) >= 0.0  # 3 samples in 4-D: singular covariances
    cm = M.confusion_matrix([0, 0, 1, 2], [0, 1, 1, 2], 3)
    assert cm.tolist() == [[1, 1, 0], [0, 1, 0], [0, 0, 1]] and M.accuracy([0, 0, 1, 2], [0, 1, 1, 2]) == 75.0
    with pytest.raises(AnimateMeError):
        M.per_frame_error(gt[:, :10], gt)


def test_geometric_median_minimises_the_mean_distance():
    # five collinear points with an outlier: the median is the middle one, the mean is dragged away
    pts = np.zeros((5, 1, 3))
    pts[:, 0, 0] = [0.0, 1.0, 2.0, 3.0, 100.0]
    gm = M.geometric_median(pts)
    assert gm.shape == (1, 3) and gm[0] == pytest.approx([2.0, 0, 0], abs=1e-4)
    # an equilateral triangle: the Fermat point is the centroid; a square with its centre: the centre
    tri = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0]], float)[:, None]
    assert M.geometric_median(tri)[0] == pytest.approx(tri.mean(0)[0], abs=1e-5)
    sq = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [2, 2, 0], [1, 1, 0]], float)[:, None]
    assert M.geometric_median(sq)[0] == pytest.approx([1, 1, 0], abs=1e-6)
    # batched [M,K,N,3]: every point on its own, and no perturbation does better
    rng = np.random.default_rng(3)
    x = rng.standard_normal((9, 4, 6, 3)) * np.array([1.0, 0.2, 3.0])
    x[0] += 8.0                                           # one far sample per point
    y = M.geometric_median(x).astype(np.float64)
    cost = lambda c: np.linalg.norm(x - c[None], axis=-1).mean(0)   # [K,N]
    c0 = cost(y)
    assert np.all(c0 <= cost(x.mean(0)) + 1e-9) and (c0 < cost(x.mean(0)) - 1e-3).mean() > 0.9
    for _ in range(20):
        assert np.all(c0 <= cost(y + 1e-3 * rng.standard_normal(y.shape)) + 1e-9)
    assert M.geometric_median(x[:, 1:2, 2:3])[0, 0] == pytest.approx(y[1, 2], abs=1e-5)
    assert np.allclose(M.geometric_median(x[:2]), x[:2].mean(0), atol=1e-6)   # M = 2: the mean
    with pytest.raises(AnimateMeError):
        M.geometric_median(np.zeros((3, 4, 2)))


# ------------------------------------------------------------------------------------ classifier
def test_classifier_separates_classes_and_round_trips(data, clf, tmp_path):
    test = data.test_indices
    pred, feat = clf.predict(data.deformations[test])
    assert feat.shape == (test.size, FAST_CLF.hidden)
    assert (pred == data.label[test]).mean() >= 0.9
    # PCA fitted on training animations only, with the requested dimension
    assert clf.pca_components.shape == (FAST_CLF.pca_dim, data.num_vertices * 3)
    path = save_classifier(clf, tmp_path / "classifier.pt")
    blob = torch.load(path, weights_only=True)
    assert blob["format"] == "animateme.classifier/1"
    assert json.loads((tmp_path / "classifier.json").read_text())["config"]["pca_dim"] == FAST_CLF.pca_dim
    again = load_classifier(path)
    p2, f2 = again.predict(data.deformations[test])
    assert np.array_equal(p2, pred) and np.allclose(f2, feat, atol=1e-6)
    # training is seeded: the same config gives the same weights
    clf2 = train_classifier(data.deformations, data.label, data.train_indices, data.classes,
                            ClassifierConfig(**{**FAST_CLF.__dict__, "steps": 20}))
    clf3 = train_classifier(data.deformations, data.label, data.train_indices, data.classes,
                            ClassifierConfig(**{**FAST_CLF.__dict__, "steps": 20}))
    assert torch.equal(clf2.fc2.weight, clf3.fc2.weight)


# ------------------------------------------------------------------------------------ protocol
@pytest.fixture(scope="module")
def evaluated(data, clf):
    methods = [_oracle(data), _wrong_class(data), _noisy(data), from_baseline(fit_mean(data), "mean")]
    return run_evaluation(data, methods, clf, samples=4, seed=0)


def test_protocol_numbers(data, evaluated):
    res, arrays = evaluated
    rows = {r["key"]: r for r in res["rows"]}
    assert list(rows) == ["gt", "oracle", "wrong", "noisy", "mean"]
    gt = rows["gt"]
    assert gt["specificity_mm"] == {"mean": 0.0, "std": 0.0}  # GT against itself
    assert gt["accuracy"] >= 90.0
    # the oracle is the ground truth: zero error, GT's accuracy, FD ~ 0, acceleration ratio 1
    o = rows["oracle"]
    assert o["specificity_mm"]["mean"] == 0.0 and o["accuracy"] == gt["accuracy"]
    assert o["fd"] == pytest.approx(0.0, abs=1e-3) and o["acceleration_ratio"] == pytest.approx(1.0)
    assert o["animations"] == data.test_indices.size and o["samples_per_item"] == 1
    # another class's animation: far below GT accuracy (chance is 33 %), large error, big FD
    w = rows["wrong"]
    assert w["accuracy"] <= 20.0 and w["specificity_mm"]["mean"] > 1.0 and w["fd"] > 10 * (o["fd"] + 1e-3)
    assert np.trace(np.asarray(w["confusion"])) == round(w["accuracy"] / 100 * w["animations"])
    # noisy GT: each coordinate N(0, 1 mm) -> mean vertex distance = E|chi_3| * 1 mm = 1.596 mm
    nz = rows["noisy"]
    assert nz["samples_per_item"] == 4 and nz["animations"] == 4 * data.test_indices.size
    assert nz["specificity_mm"]["mean"] == pytest.approx(1.596, rel=0.03)
    assert nz["diversity_mm"] == pytest.approx(np.sqrt(2) * 1.596, rel=0.03)
    # the mean of 4 such samples has per-coordinate std 0.5 mm -> 0.5 * 1.596 mm
    assert nz["specificity_of_sample_mean_mm"]["mean"] == pytest.approx(0.5 * 1.596, rel=0.05)
    assert o["specificity_of_sample_mean_mm"]["mean"] == 0.0
    assert nz["acceleration_ratio"] > 2.0  # white noise is far rougher than the ground truth
    assert len(nz["per_frame_mm"]) == data.num_frames
    assert arrays["final_vertex_mm"]["noisy"].shape == (data.num_vertices,)
    assert arrays["examples_mm"]["noisy"].shape == (3, data.num_vertices)


def test_report_rows_and_json_markdown_agree(data, evaluated, tmp_path):
    res, arrays = evaluated
    res = dict(res, skipped=[{"key": "ours-local", "name": "Ours-Local", "reason": "no --local-ckpt given"}])
    written = write_report(res, arrays, tmp_path, faces=data.faces, mean_mesh=data.neutral.mean(0))
    md = (tmp_path / "report.md").read_text()
    js = json.loads((tmp_path / "report.json").read_text())
    assert js == written and md == render_markdown(js)
    for f in ("per_frame_specificity.png", "confusion_matrices.png", "heatmaps.png"):
        assert (tmp_path / f).stat().st_size > 1000 and f"({f})" in md
    # Table 1: one row per method with the JSON numbers
    table = md.split("## Table 1")[1].split("##")[0]
    parsed = {m.group(1): (m.group(2), m.group(3), m.group(4)) for m in
              re.finditer(r"^\| ([^|]+?) \| ([\d.—]+) \| ([\d.—]+) ± ([\d.—]+) \|$", table, re.M)}
    assert list(parsed) == ["GT", "Oracle", "Wrong class", "Noisy GT", "Mean interpolation"]
    for r in js["rows"]:
        sp = r["specificity_mm"]
        assert parsed[r["name"]] == (fmt_num(r["accuracy"]), fmt_num(sp["mean"]), fmt_num(sp["std"]))
    extra = md.split("## More metrics")[1].split("##")[0]
    for r in js["rows"]:
        line = next(ln for ln in extra.splitlines() if ln.startswith(f"| {r['name']} |"))
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[4] == fmt_num(r["diversity_mm"]) and cells[7] == fmt_num(r["fd"])
        assert cells[3] == fmt_num(r.get("specificity_of_sample_mean_mm", r["specificity_mm"])["mean"])
    assert "**Ours-Local** skipped: no --local-ckpt given" in md
    assert "| Ours-Varying | 78.90 | 1.61 |" in md  # paper reference table


def test_pipeline_end_to_end_with_skips(data, clf, tmp_path):
    from animateme.evaluate.pipeline import evaluate

    res = evaluate(data, tmp_path, methods="ours-extreme,ours-local,lstm,mean", samples=2, classifier=clf,
                   extra_methods=[_noisy(data)])
    keys = [r["key"] for r in res["rows"]]
    assert keys == ["gt", "mean", "noisy"]
    skipped = {s["key"]: s["reason"] for s in res["skipped"]}
    assert set(skipped) == {"ours-extreme", "ours-local", "lstm"}
    assert "--local-ckpt" in skipped["ours-local"] and "baseline train lstm" in skipped["lstm"]
    md = (tmp_path / "report.md").read_text()
    assert "**Ours-Extreme** skipped" in md and (tmp_path / "classifier.pt").exists()
    assert torch.load(tmp_path / "classifier.pt", weights_only=True)["format"] == "animateme.classifier/1"
    with pytest.raises(AnimateMeError, match="--methods"):
        evaluate(data, tmp_path, methods="ours,nope", classifier=clf)


def test_method_with_wrong_shape_is_a_user_error(data, clf):
    bad = Method("bad", "Bad", lambda *a: np.zeros((1, 3, 7, 3), np.float32), stochastic=False)
    with pytest.raises(AnimateMeError, match=r"method bad: expected deformations \[S,10,100,3\]"):
        run_evaluation(data, [bad], clf, samples=1)


def test_cli_evaluate_and_baseline_train(data, tmp_path):
    from typer.testing import CliRunner

    from animateme.cli import app

    prepared = tmp_path / "toy.npz"
    data.save(prepared)
    runner = CliRunner()
    r = runner.invoke(app, ["baseline", "train", "mean", "--data", str(prepared), "--out", str(tmp_path / "mean")])
    assert r.exit_code == 0, r.output
    assert torch.load(tmp_path / "mean" / "baseline.pt", weights_only=True)["kind"] == "mean"
    r = runner.invoke(app, ["evaluate", "--data", str(prepared), "--out", str(tmp_path / "rep"),
                            "--methods", "mean,ours-extreme", "--baseline-ckpt", f"mean={tmp_path / 'mean'}",
                            "--classifier-steps", "60", "--pca-dim", "8", "--samples", "2"])
    assert r.exit_code == 0, r.output
    js = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert [x["key"] for x in js["rows"]] == ["gt", "mean"] and js["classifier"]["pca_dim"] == 8
    assert "Mean interpolation" in r.output and "skipped Ours-Extreme" in r.output


# ------------------------------------------------------------------------------------ "ours"
def test_ours_adapter_passes_the_protocol_inputs(data, clf, monkeypatch, tmp_path):
    """ours_method -> animateme.generation.generate: class name, the held-out progression, intensity
    1 (extreme) or the item's extremeness (varying), S samples, the item's seed; uses .deformations."""
    import types

    import animateme.generation as G
    from animateme.evaluate.methods import ours_method

    calls = []
    fake_model = types.SimpleNamespace(classes=list(data.classes), path="fake.pt")

    def fake_generate(neutral, expression, intensity, *, frames, progression, samples, seed, sampler, checkpoint, **kw):
        assert checkpoint is fake_model
        calls.append((expression, float(intensity), np.asarray(progression).copy(), samples, seed, sampler, kw))
        d = np.zeros((samples, frames, neutral.shape[0], 3), np.float32)
        return types.SimpleNamespace(deformations=d, animations=d + neutral)

    monkeypatch.setattr(G, "generate", fake_generate)
    monkeypatch.setattr(G, "load_checkpoint", lambda ckpt, device=None: fake_model)
    ext = ours_method("fake.pt", "ours-extreme", data.classes, sampler="ddim", steps=7)
    var = ours_method("fake.pt", "ours-varying", data.classes)
    res, _ = run_evaluation(data, [ext, var], clf, samples=3, seed=5)
    test = data.test_indices
    assert len(calls) == 2 * test.size
    for j, a in enumerate(test):
        e, v = calls[j], calls[test.size + j]
        assert e[0] == v[0] == data.classes[data.label[a]]
        assert e[1] == 1.0 and v[1] == pytest.approx(float(data.extremeness[a]))
        assert np.array_equal(e[2], data.progression[a]) and e[3] == 3 and e[4] == 5 + a
        assert e[5] == "ddim" and e[6] == {"steps": 7, "temperature": 1.0, "anchor": True, "vary": 0.0} and v[5] == "dpm++2m-sde"
    rows = {r["key"]: r for r in res["rows"]}
    assert rows["ours-varying"]["intensity"] == "varying" and rows["ours-extreme"]["sampler"] == "ddim (7 steps), t_s = T"
    assert rows["ours-extreme"]["animations"] == 3 * test.size
    calls.clear()  # the neutral anchor can be turned off (evaluate --no-anchor)
    run_evaluation(data, [ours_method("fake.pt", "ours-extreme", data.classes, anchor=False)], clf, samples=1, seed=5)
    assert len(calls) == test.size and all(c[6]["anchor"] is False for c in calls)


def test_ours_end_to_end_with_a_tiny_checkpoint(data, clf, tmp_path):
    from animateme.evaluate.pipeline import evaluate
    from animateme.generation import generate
    from animateme.nn.denoiser import DenoiserConfig
    from animateme.train import TrainConfig, train

    cfg = TrainConfig(steps=10, batch_size=8, log_every=10, threads=1,
                      model=DenoiserConfig(channels=(8, 8, 8), encoder_convs=(1, 1, 1), decoder_convs=(1, 1, 1),
                                           signal_dim=3, identity_encoder=False))
    ckpt = train(data, tmp_path / "run", cfg, progress=False)
    one = generate(data.neutral[0], data.classes[0], 1.0, frames=data.num_frames, samples=1, sampler="ddim",
                   steps=2, checkpoint=ckpt)
    assert one.animations.shape == (1, data.num_frames, data.num_vertices, 3)
    res = evaluate(data, tmp_path / "rep", ckpt=ckpt, local_ckpt=ckpt, methods="ours-extreme,ours-varying,ours-local",
                   samples=2, sampler="ddim", steps=3, classifier=clf, max_items=3, extra_temperatures=(0.0,))
    rows = {r["key"]: r for r in res["rows"]}
    assert set(rows) == {"gt", "ours-extreme", "ours-varying", "ours-varying@0", "ours-local"}
    stochastic = [k for k in rows if k not in ("gt", "ours-varying@0")]
    assert all(rows[k]["animations"] == 6 and rows[k]["seconds_per_animation"] > 0 for k in stochastic)
    assert rows["ours-extreme"]["diversity_mm"] > 0  # different noise, different samples
    # temperature 0 draws no noise: a deterministic method, one animation per item
    t0 = rows["ours-varying@0"]
    assert t0["name"] == "Ours-Varying (τ = 0)" and t0["intensity"] == "varying" and "τ = 0" in t0["sampler"]
    assert t0["animations"] == 3 and t0["samples_per_item"] == 1 and t0["diversity_mm"] == 0.0
    assert t0["specificity_of_sample_mean_mm"]["mean"] == pytest.approx(t0["specificity_mm"]["mean"], rel=1e-6)
    assert "Ours-Varying (τ = 0)" in (tmp_path / "rep" / "report.md").read_text()
    assert "- Ours rows: neutral anchor on" in (tmp_path / "rep" / "report.md").read_text()
    assert res["config"]["extra_temperatures"] == [0.0] and res["config"]["anchor"] is True


def test_cli_user_errors_are_one_line(tmp_path, capsys):
    from animateme.cli import main

    with pytest.raises(SystemExit) as e:
        main(["evaluate", "--data", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "r")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "missing.npz" in err and "\n" not in err
    with pytest.raises(SystemExit) as e:
        main(["baseline", "train", "vae", "--data", str(tmp_path / "x.npz"), "--out", str(tmp_path / "o")])
    assert e.value.code == 2 and "expected one of lstm, mo3dgan, mean" in capsys.readouterr().err
    for flag, value, needle in (("--temperature", "2.5", "--temperature"), ("--extra-temperatures", "0.5,x", "--extra-temperatures"),
                                ("--extra-temperatures", "-1", "--extra-temperatures")):
        with pytest.raises(SystemExit) as e:
            main(["evaluate", "--data", str(tmp_path / "missing.npz"), flag, value])
        err = capsys.readouterr().err.strip()
        assert e.value.code == 2 and needle in err and "\n" not in err  # checked before the data is read


def test_cluster_bootstrap_resamples_whole_subjects():
    from animateme.evaluate.run import bootstrap_ci, paired_ratio

    rng = np.random.default_rng(0)
    # 4 subjects x 30 animations; two subjects score 0, two score 10: the animations are not
    # independent draws, and only resampling subjects shows how little 4 subjects pin the mean down
    groups = np.repeat(["a", "b", "c", "d"], 30)
    v = np.repeat([0.0, 0.0, 10.0, 10.0], 30) + 0.1 * rng.standard_normal(120)
    lo, hi = bootstrap_ci(v)
    glo, ghi = bootstrap_ci(v, groups=groups)
    assert hi - lo < 2.5 and lo < 5.0 < hi                  # items: about +-1.8 around 5
    assert glo < 1.5 and ghi > 8.5                           # subjects: nearly 0 to 10
    # one item per group is the item bootstrap itself, resample for resample
    assert bootstrap_ci(v, groups=np.arange(120)) == pytest.approx(bootstrap_ci(v), abs=1e-12)
    # the paired ratio keeps the pairing inside the drawn subjects
    den = 1.0 + np.repeat([1.0, 2.0, 3.0, 4.0], 30)
    num = 0.9 * den                                          # exactly 0.9 in every subject
    r = paired_ratio(num, den, groups=groups)
    assert r["ratio"] == pytest.approx(0.9) and r["ci95"] == pytest.approx([0.9, 0.9], abs=1e-9)
    num2 = den * np.repeat([0.6, 0.8, 1.0, 1.2], 30)          # the ratio differs by subject
    ri, rg = paired_ratio(num2, den), paired_ratio(num2, den, groups=groups)
    assert rg["ratio"] == ri["ratio"] and (rg["ci95"][1] - rg["ci95"][0]) > 2 * (ri["ci95"][1] - ri["ci95"][0])
    assert bootstrap_ci(v, groups=np.zeros(120)) is None and paired_ratio(num, den, groups=np.zeros(120)) is None
    with pytest.raises(ValueError):
        bootstrap_ci(v, groups=groups[:119])


def test_training_mean_signal_intervals_and_paired_ratios(data, clf, tmp_path):
    """The "training-mean" row gets each class's training mean progression and extremeness (nothing
    from the held-out animation); rows carry bootstrap intervals and paired ratios to mean
    interpolation; the report shows them; the training-subject gap is measured."""
    from animateme.evaluate.pipeline import evaluate

    mean = fit_mean(data)
    seen = []

    def fn(neutral, label, progression, intensity, n, seed):
        seen.append((int(label), np.array(progression), float(intensity)))
        return np.repeat(mean.means[label][None], n, 0)     # exactly mean interpolation

    tm = Method("tm", "Training-mean copy", fn, stochastic=False, intensity="training-mean")
    far = Method("far", "Far", lambda ne, la, pr, it, n, se: np.repeat(2 * mean.means[la][None], n, 0),
                 stochastic=False)
    res, _ = run_evaluation(data, [tm, far, from_baseline(mean, "mean")], clf, samples=2)
    tr = data.train_indices
    assert len(seen) == data.test_indices.size
    for label, prog, inten in seen:
        idx = tr[data.label[tr] == label]
        np.testing.assert_allclose(prog, data.progression[idx].mean(0), rtol=1e-6)
        assert inten == pytest.approx(float(data.extremeness[idx].mean()), rel=1e-6)
    rows = {r["key"]: r for r in res["rows"]}
    r = rows["tm"]["specificity_over_mean_interpolation"]
    assert r["ratio"] == pytest.approx(1.0) and r["ci95"] == pytest.approx([1.0, 1.0])
    f = rows["far"]["specificity_over_mean_interpolation"]
    assert f["ratio"] > 1.0 and f["ci95"][0] <= f["ratio"] <= f["ci95"][1]
    sp = rows["mean"]["specificity_mm"]
    assert sp["ci95"][0] < sp["mean"] < sp["ci95"][1]
    assert 0 <= rows["gt"]["accuracy_ci95"][0] <= rows["gt"]["accuracy"] <= rows["gt"]["accuracy_ci95"][1] <= 100
    # the ground truth's spread around its class's training mean is what mean interpolation scores
    assert res["gt_spread_mm"]["mean"] == pytest.approx(sp["mean"], rel=1e-5)
    md = render_markdown(res)
    assert "## Intervals and the simplest baseline" in md and "×1.000 [1.000, 1.000]" in md
    # the same ratios over held-out subjects (cluster bootstrap) and per subject
    osub = res["over_subjects"]
    names = sorted({data.subjects[data.subject[a]] for a in data.test_indices})
    assert sorted(osub["subjects"]) == names and len(names) >= 2 and set(osub["rows"]) == {"tm", "far"}
    assert all(v == pytest.approx(1.0) for v in osub["rows"]["tm"]["per_subject"].values())
    fs = osub["rows"]["far"]
    assert all(v > 1.0 for v in fs["per_subject"].values())
    assert fs["specificity_over_mean_interpolation"]["ratio"] == pytest.approx(f["ratio"])
    lo, hi = fs["specificity_over_mean_interpolation"]["ci95"]
    assert min(fs["per_subject"].values()) - 1e-9 <= lo <= f["ratio"] <= hi <= max(fs["per_subject"].values()) + 1e-9
    ref = np.asarray(res["per_item_specificity_mm"]["mean"])
    test_subj = np.asarray([data.subjects[data.subject[a]] for a in data.test_indices])
    for n in names:
        assert osub["mean_interpolation_mm"][n] == pytest.approx(ref[test_subj == n].mean())
    assert "### Over subjects" in md and f"{names[0]} (spec. ratio)" in md
    # through the pipeline: the held-out / training-subject gap of mean interpolation
    out = evaluate(data, tmp_path / "rep", methods="mean", classifier=clf, noise_floor_mm=0.2)
    g = out["training_subjects"]
    assert g["animations"] == out["dataset"]["test_animations"] and set(g["rows"]) == {"mean"}
    # as many training animations as held-out ones, spread over every training subject
    train_names = sorted({data.subjects[data.subject[a]] for a in data.train_indices})
    assert len(train_names) > len(names) and sorted(g["subjects"]) == train_names
    row = g["rows"]["mean"]
    assert row["ratio"] == pytest.approx(row["heldout_mm"] / row["train_mm"])
    assert not set(g["subjects"]) & set(out["dataset"]["test_subjects"])
    text = (tmp_path / "rep" / "report.md").read_text()
    assert "Training subjects vs held-out subjects" in text and "Noise floor of this data" in text
    assert "bench_crossval.py --matched` measures it on the same performances" in text


def test_evaluate_takes_one_settings_object_or_its_keywords(data, clf, tmp_path):
    """evaluate(settings=EvalSettings(...)) and the same options as keywords give the same report
    numbers; keywords override the object's fields; an unknown option is a TypeError."""
    from animateme.evaluate.pipeline import EvalSettings, evaluate

    st = EvalSettings(methods="mean", training_gap=False, max_items=3, noise_floor_mm=0.3)
    a = evaluate(data, tmp_path / "a", settings=st, classifier=clf)
    b = evaluate(data, tmp_path / "b", methods="mean", training_gap=False, max_items=3, noise_floor_mm=0.3,
                 classifier=clf)
    ra, rb = ({r["key"]: r for r in res["rows"]} for res in (a, b))
    assert set(ra) == set(rb) == {"gt", "mean"}
    assert ra["mean"]["specificity_mm"] == rb["mean"]["specificity_mm"]
    assert a["dataset"]["test_animations"] == 3 and a["noise_floor_mm"] == 0.3 and "training_subjects" not in a
    # --max-items spreads the quick run over the held-out subjects (the first 3 are one subject's)
    assert len(a["dataset"]["test_subjects"]) == len({data.subject[i] for i in data.test_indices}) == 2
    c = evaluate(data, tmp_path / "c", settings=st, classifier=clf, max_items=2)
    assert c["dataset"]["test_animations"] == 2 and c["config"]["max_items"] == 2
    with pytest.raises(TypeError, match="sampels"):
        evaluate(data, tmp_path / "d", settings=st, classifier=clf, sampels=3)


def test_balanced_items_spread_over_expressions_then_subjects():
    """n of the items cover every expression as evenly as possible, then every subject; a stride
    over items ordered subject by subject picks the same few expressions from every subject."""
    from animateme.errors import AnimateMeError
    from animateme.evaluate.run import balanced_items

    subjects = np.repeat(np.arange(12), 12)            # 12 subjects x 12 expressions, subject-major
    labels = np.tile(np.arange(12), 12)
    held = np.arange(24, 36).tolist() + np.arange(84, 96).tolist() + np.arange(108, 120).tolist()
    pick = balanced_items(held, labels, subjects, 12)
    assert sorted(labels[pick]) == list(range(12))                     # every expression once
    assert sorted(np.bincount(subjects[pick], minlength=12)[[2, 7, 9]]) == [4, 4, 4]
    assert list(pick) == sorted(pick) and set(pick) <= set(held)
    stride = np.asarray(held)[::3][:12]                                # what --max-items 12 did before
    assert sorted(set(labels[stride])) == [0, 3, 6, 9]
    train = [a for a in range(144) if a not in set(held)]              # 9 subjects x 12 expressions
    p36 = balanced_items(train, labels, subjects, 36)
    assert np.bincount(labels[p36]).tolist() == [3] * 12
    assert sorted(np.bincount(subjects[p36])[np.bincount(subjects[p36]) > 0].tolist()) == [4] * 9
    # a missing animation: still every expression, the subjects as even as it allows
    gappy = [a for a in held if a != 24]
    pg = balanced_items(gappy, labels, subjects, 12)
    assert sorted(labels[pg]) == list(range(12)) and 24 not in pg
    assert list(balanced_items(held, labels, subjects, None)) == held
    assert list(balanced_items(held, labels, subjects, 99)) == held
    with pytest.raises(AnimateMeError, match="expected >= 1"):
        balanced_items(held, labels, subjects, 0)
