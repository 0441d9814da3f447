"""The evaluation protocol: metrics, list handling (the protocol lists, any subset, a plain folder),
the real PCPNet layout, the report files and pictures, and the `evaluate` / `predict` commands."""
import json
import os
import shutil

import numpy as np
import pytest

from msecnet import evaluation, io
from msecnet.cli import main
from msecnet.data import suite
from msecnet.evaluation import metrics, report


pytestmark = pytest.mark.usefixtures("built_backend")


def _has_matplotlib():
    try:
        import matplotlib  # noqa: F401
        return True
    except ImportError:
        return False


# ------------------------------------------------------------------------------------- metrics
def test_angle_errors_are_unoriented():
    gt = np.array([[0, 0, 1.0], [0, 0, 1], [1, 0, 0], [0, 1, 0]])
    pred = np.array([[0, 0, -2.0], [0, 1, 1], [1, 1e-9, 0], [1, 0, 0]])
    np.testing.assert_allclose(metrics.angle_errors(pred, gt), [0, 45, 0, 90], atol=1e-6)
    errors = np.array([3.0, 4.0, 12.0, 40.0])
    assert metrics.rmse(errors) == pytest.approx(np.sqrt((9 + 16 + 144 + 1600) / 4))
    assert metrics.pgp(errors) == {5: 0.5, 10: 0.5, 15: 0.75, 20: 0.75, 25: 0.75, 30: 0.75}
    angles, share = metrics.pgp_curve(errors)
    assert share[0] == 0 and share[-1] == 1 and (np.diff(share) >= 0).all()
    for bad in (np.full((1, 3), np.nan), np.zeros((1, 3)), [[0.0, np.inf, 0.0]]):
        with pytest.raises(ValueError, match="predicted normals: 1 of 1 are of zero length or NaN/Inf; cannot score them"):
            metrics.angle_errors(bad, gt[:1])
    tiny = np.array([[0.0, 0.0, 1e-200], [3e-170, 4e-170, 0.0]])  # their squares underflow to zero
    np.testing.assert_allclose(metrics.angle_errors(tiny, [[0, 0, 1.0], [0.6, 0.8, 0]]), [0, 0], atol=1e-6)


# ----------------------------------------------------------------------------------- test data
def _protocol_folder(root, n=1500):
    """A PCPNet-layout folder with all six protocol lists, two analytic clouds per list."""
    names = {}
    for list_name, suffix in suite.TEST_LISTS:
        names[list_name] = []
        for shape in ("sphere_analytic", "torus_analytic"):
            cloud = f"{shape}{suffix}"
            points, normals, pidx = suite.make_cloud(suite.analytic_source(shape), suffix, n, 300,
                                                     suite.cloud_seed(cloud))
            io.write_pcpnet_shape(root, cloud, points, normals, pidx=pidx)
            names[list_name].append(cloud)
        io.write_list(os.path.join(root, "list", list_name + ".txt"), names[list_name])
    return names


@pytest.fixture(scope="module")
def protocol_dir(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("protocol"))
    return root, _protocol_folder(root)


def test_evaluate_protocol_lists(protocol_dir):
    root, names = protocol_dir
    results, per_point = evaluation.evaluate(root, method="jet", k=16, show_progress=False)
    assert list(results["lists"]) == list(evaluation.PROTOCOL_LISTS)
    # every number is recomputed here from the returned per-point errors and a direct estimate
    cloud = names["testset_no_noise"][0]
    points, normals, pidx = evaluation.load_cloud(root, cloud)
    direct = evaluation.predict_normals(points, "jet", 16, query_idx=pidx)
    errors = metrics.angle_errors(direct, normals[pidx])
    np.testing.assert_allclose(per_point[cloud][0], errors, atol=1e-4)
    assert results["shapes"][cloud]["rmse"] == pytest.approx(metrics.rmse(errors), abs=1e-4)
    for list_name, clouds in names.items():
        assert results["lists"][list_name]["mean_rmse"] == pytest.approx(
            np.mean([results["shapes"][c]["rmse"] for c in clouds]))
    assert results["average"] == pytest.approx(np.mean([results["lists"][n]["mean_rmse"] for n in names]))
    # noise hurts, as it must
    lists = results["lists"]
    assert lists["testset_no_noise"]["mean_rmse"] < lists["testset_med_noise"]["mean_rmse"] \
        < lists["testset_high_noise"]["mean_rmse"]
    table = report.table_markdown([results])
    assert table.splitlines()[0] == ("| Method | No noise | Low noise | Med noise | High noise | Striped | Gradient "
                                     "| Average |")
    assert f"{results['average']:.2f}" in table.splitlines()[2]


def test_subset_of_lists_has_no_average(protocol_dir):
    root, _ = protocol_dir
    results, _ = evaluation.evaluate(root, lists=["testset_low_noise"], method="pca", k=8, show_progress=False)
    assert list(results["lists"]) == ["testset_low_noise"] and results["average"] is None
    assert report.table_markdown([results]).splitlines()[2].endswith("| - |")


def test_evaluate_command_writes_report_json_and_pictures(protocol_dir, tmp_path):
    root, _ = protocol_dir
    figures = _has_matplotlib()
    args = ["evaluate", root, "--method", "pca", "--k", "12", "--list", "testset_no_noise", "testset_high_noise",
            "--json", str(tmp_path / "r.json"), "--out", str(tmp_path / "out")] + ([] if figures else ["--no-figures"])
    assert main(args) == 0
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["method"] == "pca" and data["k"] == 12 and set(data["lists"]) == {"testset_no_noise",
                                                                                   "testset_high_noise"}
    errors = np.load(tmp_path / "r_errors.npz")
    assert errors["sphere_analytic/errors"].shape == (300,)
    assert (tmp_path / "out" / "report.md").read_text().startswith("# Normal estimation: PCA (k=12)")
    if not figures:
        pytest.skip("matplotlib is not installed: pictures not checked")
    assert (tmp_path / "out" / "pgp.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "out" / "renders" / "torus_analytic_noise_white_1.00e-01.png").is_file()


def test_an_interrupted_evaluation_resumes_from_the_kept_scores(protocol_dir, tmp_path, monkeypatch):
    root, names = protocol_dir
    run = dict(lists=["testset_no_noise"], method="pca", k=10, show_progress=False, done_dir=str(tmp_path / "kept"))
    first, first_points = evaluation.evaluate(root, **run)
    scored = []
    real = evaluation.evaluate_cloud

    def counting(points, *args, **kwargs):
        scored.append(len(points))
        return real(points, *args, **kwargs)
    monkeypatch.setattr(evaluation, "evaluate_cloud", counting)
    again, again_points = evaluation.evaluate(root, reuse=True, **run)
    assert scored == [] and again == first  # every cloud taken from what the first run kept
    for cloud, (errors, query, points) in first_points.items():
        np.testing.assert_array_equal(again_points[cloud][0], errors)
        np.testing.assert_array_equal(again_points[cloud][1], query)
    # a kept file that cannot be read is scored again; another k is another setting
    broken = evaluation._kept_path(run["done_dir"], names["testset_no_noise"][0])
    with open(broken, "wb") as f:
        f.write(b"not a zip")
    evaluation.evaluate(root, reuse=True, **run)
    assert len(scored) == 1
    evaluation.evaluate(root, reuse=True, **dict(run, k=11))
    assert len(scored) == 1 + len(names["testset_no_noise"])


def test_the_kept_scores_are_stamped_with_the_weights():
    import torch

    from msecnet.model import MSECNet
    torch.manual_seed(0)
    model = MSECNet(d_fused=32)
    stamp = evaluation._setting("msecnet", None, "cpu", False, {"model": model})
    assert stamp == evaluation._setting("msecnet", None, "cpu", False, {"model": model})
    assert stamp != evaluation._setting("msecnet", None, "cuda", False, {"model": model})
    assert stamp != evaluation._setting("msecnet", None, "cpu", False, {"model": model.to(torch.bfloat16)})


def test_the_default_weights_and_the_same_weights_by_name_share_a_stamp():
    from msecnet.pretrained import DEFAULT_NAME, load_pretrained
    default = evaluation._setting("msecnet", None, "cpu", False, {"model": load_pretrained()})
    assert default == evaluation._setting("msecnet", None, "cpu", False, {"model": load_pretrained(DEFAULT_NAME)})


def test_evaluate_loads_the_default_weights_once_for_all_clouds(protocol_dir, monkeypatch):
    import msecnet.pretrained
    root, names = protocol_dir
    loaded, models = [], []
    real_load = msecnet.pretrained.load_pretrained
    monkeypatch.setattr(msecnet.pretrained, "load_pretrained", lambda *a, **kw: loaded.append(1) or real_load(*a, **kw))

    def fake_predict(points, method, k=None, device=None, query_idx=None, model=None):
        models.append(model)
        return np.tile(np.float32([0, 0, 1]), (len(points) if query_idx is None else len(query_idx), 1))
    monkeypatch.setattr(evaluation, "predict_normals", fake_predict)
    evaluation.evaluate(root, ["testset_no_noise"], method="msecnet", show_progress=False)
    assert len(models) == len(names["testset_no_noise"]) > 1
    assert len(loaded) == 1 and all(m is models[0] for m in models)


def test_evaluate_command_resume_and_progress_lines(protocol_dir, tmp_path, capsys):
    root, names = protocol_dir
    args = ["evaluate", root, "--method", "pca", "--k", "12", "--list", "testset_no_noise", "--no-figures",
            "--out", str(tmp_path / "out")]
    assert main(args) == 0
    err = capsys.readouterr().err  # no terminal here: one line per cloud instead of a bar
    assert f"1/{len(names['testset_no_noise'])} " in err and "RMSE" in err
    assert len(os.listdir(tmp_path / "out" / "clouds")) == len(names["testset_no_noise"])
    report_md = (tmp_path / "out" / "report.md").read_text()
    assert main(args + ["--resume"]) == 0
    assert (tmp_path / "out" / "report.md").read_text() == report_md
    capsys.readouterr()
    assert main(["evaluate", root, "--method", "pca", "--resume"]) == 2
    assert "--resume needs --out" in capsys.readouterr().err


def test_real_pcpnet_layout(shared_dir, tmp_path):
    """The genuine files: lists present, most listed clouds absent or without ground truth; the
    armadillo (trimmed to 100 evaluation points to stay fast on the reference kNN) is scored."""
    src = os.path.join(shared_dir, "data", "pcpnet")
    for ext in (".xyz", ".normals"):
        shutil.copy(os.path.join(src, "armadillo100k" + ext), tmp_path)
    shutil.copytree(os.path.join(src, "list"), tmp_path / "list")
    pidx = io.read_index_file(os.path.join(src, "armadillo100k.pidx"))[:100]
    io.write_text_array(tmp_path / "armadillo100k.pidx", pidx, fmt="%d")
    shutil.copy(os.path.join(src, "fandisk100k.xyz"), tmp_path)  # points only
    results, _ = evaluation.evaluate(str(tmp_path), lists=["trainingset_whitenoise"], method="pca", k=16,
                                     show_progress=False)
    entry = results["lists"]["trainingset_whitenoise"]
    assert entry["clouds"] == ["armadillo100k"]
    assert entry["skipped"]["fandisk100k"] == "no ground-truth normals"
    assert len(entry["skipped"]) == 31
    assert 5 < results["shapes"]["armadillo100k"]["rmse"] < 15  # PCA k=16 on 5000 points: 9.23
    with pytest.raises(FileNotFoundError, match="list 'testset_nope' not found"):
        evaluation.evaluate(str(tmp_path), lists=["testset_nope"], method="pca")


def test_user_folder_without_lists(tmp_path):
    rng = np.random.Generator(np.random.PCG64(4))
    p, n = suite.sample_with_density(suite.ANALYTIC_SHAPES["sphere_analytic"], 800, rng)
    io.write_point_cloud(tmp_path / "ball.ply", p, n)
    io.write_point_cloud(tmp_path / "ball2.xyz", p, n)  # + ball2.normals
    io.write_point_cloud(tmp_path / "no_truth.ply", p)
    results, _ = evaluation.evaluate(str(tmp_path), method="pca", k=10, show_progress=False)
    assert results["lists"][evaluation.FOLDER_LIST]["clouds"] == ["ball.ply", "ball2"]
    assert results["shapes"]["ball.ply"]["n_eval"] == 800
    assert results["shapes"]["ball.ply"]["rmse"] == pytest.approx(results["shapes"]["ball2"]["rmse"], abs=1e-3)
    assert results["shapes"]["ball.ply"]["rmse"] < 3


def test_msecnet_method_goes_through_inference(monkeypatch):
    """--method msecnet calls msecnet.inference.estimate_normals(points, model=..., device=...)."""
    import msecnet.inference as inference
    calls = {}

    def fake(points, model=None, device=None, **kw):
        calls.update(model=model, device=device, n=len(points))
        return np.tile([0, 0, 1.0], (len(points), 1))

    monkeypatch.setattr(inference, "estimate_normals", fake)
    out = evaluation.predict_normals(np.zeros((5, 3)), "msecnet", device="cpu", query_idx=[1, 3], model="m")
    assert out.shape == (2, 3) and calls == {"model": "m", "device": "cpu", "n": 5}
    with pytest.raises(ValueError, match="unknown method"):
        evaluation.predict_normals(np.zeros((5, 3)), "deepfit")


def test_predict_command_for_classical_methods(tmp_path):
    rng = np.random.Generator(np.random.PCG64(8))
    p, n = suite.sample_with_density(suite.ANALYTIC_SHAPES["torus_analytic"], 1000, rng)
    io.write_point_cloud(tmp_path / "t.xyz", p)
    assert main(["predict", str(tmp_path / "t.xyz"), "--method", "jet", "--k", "16", "--device", "cpu",
                 "-o", str(tmp_path / "t_out.ply")]) == 0
    q, m = io.read_point_cloud(tmp_path / "t_out.ply")
    np.testing.assert_allclose(q, p, atol=1e-6)
    assert np.sqrt(np.mean(metrics.angle_errors(m, n) ** 2)) < 2
    assert main(["predict", str(tmp_path / "t.xyz"), "--method", "jet", "--device", "cpu",
                 "-o", str(tmp_path / "t_out.ply")]) == 2  # refuses to overwrite


def test_evaluate_refuses_unusable_output_paths_before_scoring(protocol_dir, tmp_path, capsys, monkeypatch):
    # they used to fail with "Is a directory" / "Not a directory" after the clouds were scored
    root, _ = protocol_dir
    scored = []
    monkeypatch.setattr(evaluation, "evaluate_cloud", lambda *a, **k: scored.append(1))
    (tmp_path / "r.json").mkdir()
    (tmp_path / "out").write_text("")
    base = ["evaluate", root, "--method", "pca", "--list", "testset_no_noise", "--no-figures"]
    assert main(base + ["--json", str(tmp_path / "r.json")]) == 2
    assert f"--json {tmp_path / 'r.json'} is a folder; name the results file" in capsys.readouterr().err
    assert main(base + ["--out", str(tmp_path / "out")]) == 2
    assert f"--out {tmp_path / 'out'} is a file; name a folder for the report" in capsys.readouterr().err
    assert main(base + ["--json", str(tmp_path / "out" / "r.json")]) == 2  # a file where a folder should be
    assert f"{tmp_path / 'out'} is a file, not a folder" in capsys.readouterr().err
    assert scored == []


def test_a_broken_cloud_is_skipped_with_its_reason_and_the_others_are_scored(protocol_dir, tmp_path):
    # one zero-filled .normals used to stop the whole run after the estimate, naming no cloud
    root, names = protocol_dir
    folder = tmp_path / "data"
    shutil.copytree(root, folder)
    zeroed, short = names["testset_no_noise"][0], names["testset_med_noise"][1]
    np.savetxt(folder / f"{zeroed}.normals", np.zeros((len(np.loadtxt(folder / f"{zeroed}.xyz")), 3)))
    np.savetxt(folder / f"{short}.normals", [[0, 0, 1]])
    results, _ = evaluation.evaluate(str(folder), ["testset_no_noise", "testset_med_noise"], method="pca",
                                     show_progress=False)
    clean, noisy = results["lists"]["testset_no_noise"], results["lists"]["testset_med_noise"]
    assert "ground-truth normals of zero length or NaN/Inf" in clean["skipped"][zeroed]
    assert noisy["skipped"][short].startswith("unreadable: ") and f"{short}.normals" in noisy["skipped"][short]
    assert clean["clouds"] == names["testset_no_noise"][1:] and clean["mean_rmse"] > 0
    assert noisy["clouds"] == names["testset_med_noise"][:1] and noisy["mean_rmse"] > 0


def test_a_cloud_too_small_for_the_method_is_skipped_and_the_others_are_scored(protocol_dir, tmp_path):
    # a 10-point cloud used to stop the whole run ("the cloud has 10 points but k = 16 ..."), naming no cloud
    root, names = protocol_dir
    folder = tmp_path / "data"
    shutil.copytree(root, folder)
    tiny = names["testset_low_noise"][0]
    rng = np.random.default_rng(3)
    np.savetxt(folder / f"{tiny}.xyz", rng.normal(size=(10, 3)))
    np.savetxt(folder / f"{tiny}.normals", np.tile([0.0, 0.0, 1.0], (10, 1)))
    (folder / f"{tiny}.pidx").unlink(missing_ok=True)
    results, _ = evaluation.evaluate(str(folder), ["testset_low_noise"], method="pca", show_progress=False)
    entry = results["lists"]["testset_low_noise"]
    assert entry["skipped"][tiny].startswith("too small: the cloud has 10 points but k = 16")
    assert entry["clouds"] == names["testset_low_noise"][1:] and entry["mean_rmse"] > 0


def test_predict_normals_refuses_options_its_method_does_not_take():
    points = np.random.default_rng(0).normal(size=(50, 3))
    with pytest.raises(ValueError, match="pca takes no model options"):
        evaluation.predict_normals(points, "pca", 8, patch_size=32)
    with pytest.raises(ValueError, match="msecnet takes no k .*got k=8"):  # k was ignored without a word
        evaluation.predict_normals(points, "msecnet", 8)


def test_a_list_of_missing_clouds_is_reported_as_missing(protocol_dir, tmp_path, capsys):
    # it used to say that none of the listed clouds "has ground-truth normals"
    root, _ = protocol_dir
    (tmp_path / "typo.txt").write_text("sphere_analytc\n")
    assert main(["evaluate", root, "--method", "pca", "--list", str(tmp_path / "typo.txt")]) == 2
    err = capsys.readouterr().err
    assert "none of the listed clouds could be scored (sphere_analytc: missing: " in err
    assert "sphere_analytc.xyz: no such file" in err


def test_classical_methods_on_a_missing_gpu_say_so(protocol_dir, monkeypatch, capsys):
    # evaluate/predict --method pca --device cuda used to end in torch's AssertionError traceback
    import torch
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    root, _ = protocol_dir
    assert main(["evaluate", root, "--method", "pca", "--device", "cuda", "--list", "testset_no_noise"]) == 2
    assert "this torch has no usable CUDA device; use the CPU (--device cpu" in capsys.readouterr().err
