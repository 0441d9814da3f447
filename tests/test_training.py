"""Training: device-side patch data, exact resume, sharded checkpoints, the JSONL log, the CLI, and
DDP on two gloo processes. Tiny clouds, 64-point patches and d_fused = 32 keep every run to seconds."""
import dataclasses
import json
import os
import shutil
import socket

import numpy as np
import pytest
import torch

from msecnet import io, ops
from msecnet.training import checkpoint as ckpt
from msecnet.training.dataset import EpochSampler, PackedClouds, check_held_out
from msecnet.training.trainer import TrainConfig, Trainer, train, train_step

PATCH = 64
SHARD = 1 << 20  # 1 MB shards so that even a tiny model's checkpoint is split


def _backend():
    """Our kernels when this build has CPU kernels, else the references (a source checkout)."""
    from msecnet.ops import _lib
    have = _lib._LOAD_ERROR is None and torch._C._dispatch_has_kernel_for_dispatch_key("msecnet::knn", "CPU")
    return "native" if have else "reference"


@pytest.fixture(autouse=True)
def _one_thread():
    """The CI machine is small and shared: one intra-op thread is several times faster than two."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
    ops.set_backend("native")


def _cloud(kind, n, rng):
    """A noisy analytic surface with its exact (pre-noise) normals."""
    if kind == "sphere":
        normals = rng.normal(size=(n, 3))
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        points = normals.copy()
    elif kind == "plane":
        points = np.c_[rng.uniform(-1, 1, (n, 2)), np.zeros(n)]
        normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    else:  # cylinder
        angle, height = rng.uniform(0, 2 * np.pi, n), rng.uniform(-1, 1, n)
        normals = np.c_[np.cos(angle), np.sin(angle), np.zeros(n)]
        points = normals + np.c_[np.zeros(n), np.zeros(n), height]
    points = points + rng.uniform(-0.01, 0.01, points.shape)
    return points.astype(np.float32), normals.astype(np.float32)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """A PCPNet-layout folder: 3 training clouds, 2 held-out validation clouds, 1 test cloud."""
    root = tmp_path_factory.mktemp("pcpnet_like")
    rng = np.random.default_rng(0)
    lists = {"trainingset_whitenoise.txt": ["sphere_a", "plane_a", "cylinder_a"],
             "validationset_whitenoise.txt": ["sphere_b", "cylinder_b"], "testset_no_noise.txt": ["plane_t"]}
    for names in lists.values():
        for name in names:
            points, normals = _cloud(name.split("_")[0], 1500, rng)
            io.write_pcpnet_shape(str(root), name, points, normals)
    for list_name, names in lists.items():
        io.write_list(str(root / "list" / list_name), names)
    return str(root)


def _config(data_dir, out, **overrides):
    options = dict(data_dir=data_dir, out=str(out), epochs=3, batch_size=4, d_fused=32, patch_size=PATCH,
                   centers_per_epoch=16, val_patches=8, device="cpu", backend=_backend(), log_every=1,
                   checkpoint_minutes=60.0, shard_bytes=SHARD, show_progress=False)
    options.update(overrides)
    return TrainConfig(**options)


def _weights(run_dir):
    return ckpt.load_checkpoint(os.path.join(run_dir, "checkpoints", "last"))["model"]


def test_sampler_draws_distinct_centres_and_splits_batches_across_ranks():
    full = EpochSampler(1000, 96, 32, seed=3)
    epoch0 = torch.cat([full.next() for _ in range(full.steps_per_epoch)])
    assert full.epoch == 1 and full.position == 0
    assert epoch0.unique().numel() == 96 and int(epoch0.max()) < 1000
    assert not torch.equal(full.batch(1, 0), full.batch(0, 0))        # a fresh draw every epoch
    ranks = [EpochSampler(1000, 96, 32, seed=3, rank=r, world_size=2) for r in range(2)]
    shares = torch.cat([s.batch(0, 1) for s in ranks]).sort().values
    assert torch.equal(shares, full.batch(0, 1))                        # the ranks share one global batch
    resumed = EpochSampler(1000, 96, 32, seed=3)
    resumed.load_state_dict(full.state_dict())
    assert torch.equal(resumed.next(), full.next())
    with pytest.raises(ValueError, match="num_points"):
        EpochSampler(999, 96, 32, seed=3).load_state_dict(full.state_dict())


def test_patches_come_from_their_own_cloud_with_rotated_normals(data_dir):
    clouds = PackedClouds.from_list(data_dir, "trainingset_whitenoise.txt", "cpu", PATCH)
    ops.set_backend(_backend())
    centers = torch.tensor([5, 1400, 1500, 2999, 4000])
    xyz, gt, cloud = clouds.patches(centers, PATCH)
    assert xyz.shape == gt.shape == (5, PATCH, 3)
    assert cloud.tolist() == [0, 0, 1, 1, 2]
    assert torch.allclose(xyz[:, 0], torch.zeros(3), atol=1e-6)         # row 0 is the centre
    assert torch.allclose(torch.linalg.vector_norm(gt, dim=-1), torch.ones(5, PATCH), atol=1e-5)
    # the plane's normal is (0, 0, 1) in cloud axes; in the PCA frame it is the third axis
    assert torch.allclose(gt[2:4, :, 2].abs(), torch.ones(2, PATCH), atol=1e-3)


def test_validation_refuses_training_and_test_clouds(data_dir):
    with pytest.raises(ValueError, match="training clouds"):
        check_held_out(data_dir, ["sphere_a", "plane_a"], ["sphere_a"])
    with pytest.raises(ValueError, match="testset_no_noise"):
        check_held_out(data_dir, ["sphere_a"], ["plane_t_noise_white_1.00e-02"])   # a test shape, noisier
    check_held_out(data_dir, ["sphere_a"], ["sphere_b_ddist_minmax"])


def test_loss_decreases_on_a_fixed_batch(data_dir, tmp_path):
    trainer = Trainer(_config(data_dir, tmp_path / "run"))
    xyz, gt, _ = trainer.train_data.patches(trainer.sampler.batch(0, 0), PATCH)
    losses = [float(train_step(trainer.model, trainer.optimizer, xyz, gt, trainer.autocast)) for _ in range(6)]
    assert losses[-1] < 0.8 * losses[0], losses


def test_resume_reproduces_an_uninterrupted_run(data_dir, tmp_path):
    straight = tmp_path / "straight"
    train(_config(data_dir, straight, max_steps=6))
    split = tmp_path / "split"
    first = train(_config(data_dir, split, max_steps=3))
    assert first["reason"] == "max_steps" and first["step"] == 3
    second = train(_config(data_dir, split, max_steps=6), resume=True)
    assert second["step"] == 6 and second["epoch"] == 1
    a, b = _weights(straight), _weights(split)
    assert a.keys() == b.keys()
    for name in a:
        assert torch.equal(a[name], b[name]), name
    # steps 1-4 made one epoch: it was validated and saved as the best checkpoint too
    assert ckpt.checkpoint_exists(os.path.join(split, "checkpoints", "best"))
    for which in ("last", "best"):
        directory = os.path.join(split, "checkpoints", which)
        shards = ckpt.shard_files(directory)
        assert len(shards) > 1 and all(os.path.getsize(p) <= SHARD for p in shards)
        assert sorted(os.listdir(directory)) == sorted([ckpt.INDEX] + [os.path.basename(p) for p in shards])
    best = ckpt.load_checkpoint(os.path.join(split, "checkpoints", "best"))
    assert best["step"] == 4 and "optimizer" not in best               # export needs the weights only

    records = [json.loads(line) for line in open(split / "log.jsonl")]
    steps = [r for r in records if r["event"] == "train"]
    assert [r["step"] for r in steps] == [1, 2, 3, 4, 5, 6]
    for r in steps:
        assert {"loss", "lr", "patches_per_s", "gpu_mem_mb", "epoch", "time"} <= r.keys()
        assert np.isfinite(r["loss"]) and r["patches_per_s"] > 0
    epoch = next(r for r in records if r["event"] == "epoch")
    assert epoch["epoch"] == 1 and np.isfinite(epoch["val_loss"]) and 0 <= epoch["val_rmse_deg"] <= 90
    assert [r["resumed"] for r in records if r["event"] == "start"] == [False, True]

    with pytest.raises(FileExistsError, match="--resume"):
        Trainer(_config(data_dir, split))
    with pytest.raises(ValueError, match="d_fused"):
        Trainer(_config(data_dir, split, d_fused=48), resume=True)
    # killed before its first last checkpoint: a log (and a best checkpoint) but nothing to resume
    shutil.rmtree(split / "checkpoints" / "last")
    with pytest.raises(FileExistsError, match="no checkpoint to resume"):
        Trainer(_config(data_dir, split))


def test_checkpoint_shards_detect_corruption(tmp_path):
    state = {"weights": torch.randn(70_000), "step": 7, "nested": {"rng": [1, 2.5, "x"]}}
    directory = tmp_path / "ckpt"
    index = ckpt.save_checkpoint(str(directory), state, max_shard_bytes=100_000)
    assert len(index["shards"]) >= 3
    loaded = ckpt.load_checkpoint(str(directory))
    assert torch.equal(loaded["weights"], state["weights"]) and loaded["nested"] == state["nested"]
    shard = ckpt.shard_files(str(directory))[1]
    with open(shard, "r+b") as f:
        f.write(b"\0\0\0\0")
    with pytest.raises(RuntimeError, match="corrupt"):
        ckpt.load_checkpoint(str(directory))


def test_cli_train_resume_and_export(data_dir, tmp_path):
    from msecnet.cli import main

    run = str(tmp_path / "cli_run")
    common = [data_dir, "--out", run, "--device", "cpu", "--backend", _backend()]
    assert main(["train", *common, "--epochs", "2", "--batch-size", "4", "--d-fused", "32", "--patch-size",
                 str(PATCH), "--centers-per-epoch", "8", "--val-patches", "4", "--log-every", "1",
                 "--time-limit", "0"]) == 0                             # a spent budget: stop after one step
    assert ckpt.read_index(os.path.join(run, "checkpoints", "last"))["step"] == 1
    assert main(["train", *common, "--resume"]) == 0                     # runs to the planned 2 epochs
    last = ckpt.read_index(os.path.join(run, "checkpoints", "last"))
    assert last["step"] == 4 and last["epoch"] == 2
    out = str(tmp_path / "weights" / "tiny.pt")
    assert main(["export-weights", run, "-o", out, "--description", "test clouds"]) == 0
    with open(out[:-3] + ".json") as f:
        card = json.load(f)
    assert card["epochs_done"] == 2 and card["epochs_planned"] == 2 and card["description"] == "test clouds"
    assert card["data"]["train_clouds"] == ["sphere_a", "plane_a", "cylinder_a"]
    # the list the run resolved (its default), and the data folder as an absolute path
    assert card["data"]["val_list"] == "validationset_whitenoise" and card["data"]["dir"] == os.path.abspath(data_dir)
    assert np.isfinite(card["final_val_loss"]) and card["protocol"]["batch_size"] == 4
    from msecnet.pretrained import load_weights
    model = load_weights(out)
    best = ckpt.load_checkpoint(os.path.join(run, "checkpoints", "best"))["model"]
    assert model.config.d_fused == 32 and card["checkpoint"] == "best"
    assert all(torch.equal(v, best[k]) for k, v in model.state_dict().items())
    assert main(["export-weights", run, "-o", out]) == 2                 # never overwrites silently


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank, world_size, port, config):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world_size),
                      RANK=str(rank), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    trainer = Trainer(config)
    trainer.run()
    torch.save(trainer.model.state_dict(), os.path.join(config.out, f"rank{rank}.pt"))
    torch.distributed.destroy_process_group()


def test_ddp_two_gloo_processes_keep_identical_weights(data_dir, tmp_path):
    import torch.multiprocessing as mp

    config = _config(data_dir, tmp_path / "ddp", max_steps=2)
    os.makedirs(config.out)
    mp.spawn(_ddp_worker, args=(2, _free_port(), config), nprocs=2, join=True)
    ranks = [torch.load(os.path.join(config.out, f"rank{r}.pt"), weights_only=True) for r in range(2)]
    saved = _weights(config.out)
    for name, value in ranks[0].items():
        if value.is_floating_point() and "running" not in name:      # BN statistics are per GPU
            assert torch.equal(value, ranks[1][name]), name
            assert torch.equal(value, saved[name]), name
    index = ckpt.read_index(os.path.join(config.out, "checkpoints", "last"))
    assert index["step"] == 2 and index["meta"]["train_config"]["batch_size"] == 4


def test_cli_model_options_train_the_backbone_only_ablation(data_dir, tmp_path):
    from msecnet.cli import main
    from msecnet.training.commands import parse_model_options

    assert parse_model_options(["msec_stream=false", "num_scales=2"]) == {"msec_stream": False, "num_scales": 2}
    for bad, message in (("msec_stream=maybe", "true or false"), ("width=3", "KEY=VALUE"),
                         ("num_scales=two", "takes a int"), ("num_scales=7", "num_scales must be")):
        with pytest.raises(ValueError, match=message):
            parse_model_options([bad])
    run = str(tmp_path / "ablation")
    assert main(["train", data_dir, "--out", run, "--device", "cpu", "--backend", _backend(), "--epochs", "1",
                 "--batch-size", "4", "--d-fused", "32", "--patch-size", str(PATCH), "--centers-per-epoch", "4",
                 "--val-patches", "4", "--model-option", "msec_stream=false"]) == 0
    state = ckpt.load_checkpoint(os.path.join(run, "checkpoints", "last"))
    assert state["model_config"]["msec_stream"] is False
    assert {k.split(".")[0] for k in state["model"]} == {"encoder", "decoder", "head"}   # no MSEC stream



def test_compile_option_compiles_the_training_forward_only(data_dir, tmp_path):
    # test_model.py shows the compiled model's outputs and gradients equal the eager ones
    trainer = Trainer(_config(data_dir, tmp_path / "run", compile=True))
    assert trainer.train_forward is not trainer.model
    assert trainer.train_forward._orig_mod is trainer.model
    eager = Trainer(_config(data_dir, tmp_path / "eager", compile=False))
    assert eager.train_forward is eager.model
    default = Trainer(_config(data_dir, tmp_path / "default"))  # compile=None: compiled on CUDA only
    assert (default.train_forward is default.model) == (default.device.type != "cuda")


def _failing_compile(calls):
    def forward(xyz):
        calls.append(xyz.shape)
        raise torch._dynamo.exc.TorchDynamoException("no inductor toolchain here")
    return forward


def test_a_default_compile_that_fails_trains_eagerly(data_dir, tmp_path, capsys):
    trainer = Trainer(_config(data_dir, tmp_path / "run", max_steps=3))
    calls = []
    trainer.train_forward = _failing_compile(calls)  # what a machine without a working inductor gives
    trainer.run()
    assert len(calls) == 1 and trainer.train_forward is trainer.model and trainer.step == 3
    assert "torch.compile failed" in capsys.readouterr().err
    events = [json.loads(line)["event"] for line in open(tmp_path / "run" / "log.jsonl")]
    assert "compile_failed" in events


def test_an_explicit_compile_that_fails_is_an_error(data_dir, tmp_path):
    trainer = Trainer(_config(data_dir, tmp_path / "run", max_steps=3, compile=True))
    trainer.train_forward = _failing_compile([])
    with pytest.raises(torch._dynamo.exc.TorchDynamoException, match="no inductor toolchain"):
        trainer.run()


def test_cli_compile_switch(data_dir, tmp_path, monkeypatch):
    from msecnet.cli import main
    from msecnet.training import commands
    seen = []

    def fake_train(config, resume=False):
        seen.append(config.compile)
        return dict.fromkeys(("reason", "step", "epoch", "total_steps", "train_loss", "val_loss", "val_rmse_deg"))
    monkeypatch.setattr(commands, "train", fake_train)
    for flags in ([], ["--compile"], ["--no-compile"]):
        assert main(["train", data_dir, "--out", str(tmp_path / "run"), *flags]) == 0
    assert seen == [None, True, False]  # not given: the trainer decides by the device


@pytest.mark.parametrize("option, value", [("batch_size", 0), ("batch_size", -4), ("epochs", 0), ("epochs", -1),
                                           ("log_every", 0), ("val_patches", 0), ("patch_size", 0),
                                           ("centers_per_epoch", 0), ("max_steps", -3)])
def test_non_positive_counts_are_refused_by_name(data_dir, tmp_path, option, value):
    # they used to train zero steps and report "done", or fail with ZeroDivisionError / range() / TypeError
    flag = "--" + option.replace("_", "-")
    with pytest.raises(ValueError, match=f"{option} \\({flag}\\) must be a positive integer, got {value}"):
        _config(data_dir, tmp_path / "run", **{option: value})
    assert not os.path.exists(tmp_path / "run")


def test_cli_train_names_a_mistyped_device_plainly(data_dir, tmp_path, capsys):
    from msecnet.cli import main
    with pytest.raises(SystemExit):
        main(["train", data_dir, "--out", str(tmp_path / "run"), "--device", "gpu"])
    err = capsys.readouterr().err
    assert "unknown device 'gpu'; use cpu, cuda or cuda:N" in err and "mkldnn" not in err


def test_cli_export_never_replaces_the_card_nor_writes_weights_over_it(tmp_path, capsys):
    from msecnet.cli import main
    from msecnet.model import MSECNet, MSECNetConfig
    config = MSECNetConfig(d_fused=32)
    state = {"model": MSECNet.from_config(config).state_dict(), "model_config": config.to_dict(), "epoch": 1,
             "step": 2, "history": {}, "data": {"train_clouds": [], "val_clouds": []},
             "train_config": dataclasses.asdict(TrainConfig(data_dir="d", out="o"))}
    ckpt.save_checkpoint(str(tmp_path / "run" / "checkpoints" / "last"), state)
    # -o x.json used to write the weights and then the model card over them
    assert main(["export-weights", str(tmp_path / "run"), "-o", str(tmp_path / "x.json")]) == 2
    assert "-o names the weights file (.pt); its model card is written beside it as .json" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "x.json")
    notes = tmp_path / "w.json"
    notes.write_text("my notes")      # a .json beside the weights used to be replaced without --overwrite
    assert main(["export-weights", str(tmp_path / "run"), "-o", str(tmp_path / "w.pt")]) == 2
    assert f"{notes} already exists; choose another output or pass --overwrite" in capsys.readouterr().err
    assert notes.read_text() == "my notes" and not os.path.exists(tmp_path / "w.pt")
    assert main(["export-weights", str(tmp_path / "run"), "-o", str(tmp_path / "w.pt"), "--overwrite"]) == 0
    assert json.loads(notes.read_text())["steps"] == 2
    # a folder as -o, or as the card's path, used to fail after the export ("Is a directory: 'wdir.tmp' ->
    # 'wdir'"), leaving wdir.tmp behind, or with the weights written and the card not
    before = sorted(os.listdir(tmp_path))
    (tmp_path / "wdir").mkdir()
    (tmp_path / "v.json").mkdir()
    for out in ("wdir", "v.pt"):
        assert main(["export-weights", str(tmp_path / "run"), "-o", str(tmp_path / out), "--overwrite"]) == 2
        assert "is a folder; give a file name for the output" in capsys.readouterr().err
    assert sorted(os.listdir(tmp_path)) == sorted(before + ["wdir", "v.json"])


def test_an_out_that_is_a_file_is_refused_before_the_data_loads(data_dir, tmp_path, monkeypatch):
    # it used to load the data and build the model, then fail with "[Errno 17] File exists"
    (tmp_path / "run").write_text("")
    monkeypatch.setattr(PackedClouds, "from_list", lambda *a, **k: pytest.fail("the data was loaded"))
    with pytest.raises(NotADirectoryError, match="is a file; --out names the run folder"):
        Trainer(_config(data_dir, tmp_path / "run"))


def test_resume_refuses_other_clouds_with_the_same_number_of_points(data_dir, tmp_path):
    # PCPNet-layout clouds all have the same size, so only the names tell the data apart: a resume on
    # another folder used to continue silently on other clouds
    train(_config(data_dir, tmp_path / "run", max_steps=1, val_list=""))
    other = tmp_path / "other"
    other.mkdir()
    for src, dst in (("sphere_a", "sphere_x"), ("plane_a", "plane_a"), ("cylinder_a", "cylinder_a")):
        for ext in (".xyz", ".normals"):
            shutil.copy(os.path.join(data_dir, src + ext), other / (dst + ext))
    io.write_list(str(other / "list" / "trainingset_whitenoise.txt"), ["sphere_x", "plane_a", "cylinder_a"])
    with pytest.raises(ValueError, match=r"the checkpoint's training clouds differ from those this run's list names "
                                         r"\(only in the checkpoint: \['sphere_a'\]; only here: \['sphere_x'\]\); "
                                         r"resume with the run's data"):
        Trainer(_config(str(other), tmp_path / "run", max_steps=2, val_list=""), resume=True)


def test_far_from_origin_clouds_give_the_patches_of_the_centred_cloud(data_dir):
    """The clouds are centred and scaled in float64 before float32: at UTM-sized coordinates the raw
    float32 values merge points and garble the patches."""
    shape = io.read_pcpnet_shape(data_dir, "sphere_a", fields=("normals",))
    normals = torch.from_numpy(shape.normals)
    near = PackedClouds(["a"], [shape.points.astype(np.float64)], [normals], "cpu")
    far = PackedClouds(["a"], [shape.points.astype(np.float64) + [5e5, 5e6, 100.0]], [normals], "cpu")
    ops.set_backend(_backend())
    centers = torch.tensor([3, 700, 1499])
    (xyz_near, gt_near, _), (xyz_far, gt_far, _) = near.patches(centers, PATCH), far.patches(centers, PATCH)
    torch.testing.assert_close(xyz_far, xyz_near, atol=1e-5, rtol=0)
    torch.testing.assert_close(gt_far, gt_near, atol=1e-4, rtol=0)


def _log(run_dir):
    with open(os.path.join(run_dir, "log.jsonl")) as f:
        return [json.loads(line) for line in f]


def test_a_signal_stops_after_the_step_with_a_checkpoint_that_resumes(data_dir, tmp_path, monkeypatch):
    """Ctrl-C (SIGINT) or SIGTERM during a step: the loop finishes it, saves `last` and stops; --resume
    then gives the uninterrupted run's weights."""
    import signal
    straight = tmp_path / "straight"
    train(_config(data_dir, straight, max_steps=6))
    run = tmp_path / "interrupted"
    trainer = Trainer(_config(data_dir, run, max_steps=6, log_every=100))
    step = trainer._train_step

    def interrupted_at_step_3(xyz, gt):
        if trainer.step == 2:
            os.kill(os.getpid(), signal.SIGINT)
        return step(xyz, gt)

    monkeypatch.setattr(trainer, "_train_step", interrupted_at_step_3)
    summary = trainer.run()
    assert summary["reason"] == "interrupted" and summary["step"] == 3
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler   # the handler is put back
    assert train(_config(data_dir, run, max_steps=6), resume=True)["step"] == 6
    a, b = _weights(straight), _weights(run)
    assert all(torch.equal(a[name], b[name]) for name in a)


def test_the_clock_is_read_every_step_and_a_finished_run_says_done(data_dir, tmp_path):
    """--time-limit stops after the step it is spent in, not at the next log step; a limit spent on the
    run's last step still reports 'done'."""
    summary = train(_config(data_dir, tmp_path / "run", log_every=100, time_limit=0.0))
    assert summary["reason"] == "time_limit" and summary["step"] == 1
    one_step = train(_config(data_dir, tmp_path / "short", epochs=1, centers_per_epoch=4, time_limit=0.0))
    assert one_step["reason"] == "done" and one_step["step"] == one_step["total_steps"] == 1


@pytest.mark.parametrize("option,value", [("time_limit", -1.0), ("time_limit", float("nan")),
                                          ("checkpoint_minutes", -0.5), ("seed", 2 ** 40), ("seed", -1)])
def test_budgets_and_seeds_out_of_range_are_refused(data_dir, tmp_path, option, value):
    with pytest.raises(ValueError, match=f"--{option.replace('_', '-')}"):
        _config(data_dir, tmp_path / "run", **{option: value})


def test_records_of_an_epoch_end_step_carry_its_own_epoch_and_rate(data_dir, tmp_path):
    """Step 4 ends epoch 0: its train record says epoch 0 and the rate it trained at, though the
    epoch's end has moved both on before the record is written."""
    train(_config(data_dir, tmp_path / "run", max_steps=5))
    records = {r["step"]: r for r in _log(tmp_path / "run") if r["event"] == "train"}
    assert records[4]["epoch"] == 0 and records[4]["lr"] == records[1]["lr"] == 2e-3
    assert records[5]["epoch"] == 1 and records[5]["lr"] < 2e-3


def test_a_nan_validation_loss_is_never_the_best(data_dir, tmp_path, monkeypatch):
    losses = iter([float("nan"), 0.9, 0.8])
    monkeypatch.setattr(Trainer, "validate", lambda self: {"val_loss": next(losses), "val_rmse_deg": 1.0})
    summary = train(_config(data_dir, tmp_path / "run"))
    assert summary["best_epoch"] == 3 and summary["best_val_loss"] == 0.8
    assert [r["best"] for r in _log(tmp_path / "run") if r["event"] == "epoch"] == [False, True, True]


def test_a_non_finite_training_loss_stops_the_run_and_keeps_the_last_checkpoint(data_dir, tmp_path, monkeypatch):
    run = tmp_path / "run"
    train(_config(data_dir, run, max_steps=2))
    trainer = Trainer(_config(data_dir, run), resume=True)
    monkeypatch.setattr(trainer, "_train_step", lambda xyz, gt: torch.tensor(float("nan"), dtype=torch.float64))
    with pytest.raises(FloatingPointError, match="step 3"):
        trainer.run()
    assert ckpt.read_index(os.path.join(run, "checkpoints", "last"))["step"] == 2
    assert _log(run)[-1]["reason"] == "non_finite_loss"


def test_resume_drops_the_records_logged_after_its_checkpoint(data_dir, tmp_path):
    """A run killed after its last checkpoint had logged further steps: resuming trains them again, and
    the log keeps each step's record once."""
    run = tmp_path / "run"
    train(_config(data_dir, run, max_steps=2))
    with open(os.path.join(run, "log.jsonl"), "a") as f:  # what a killed run had logged past step 2
        for step in (3, 4):
            f.write(json.dumps({"event": "train", "step": step, "epoch": 0, "loss": 1.0}) + "\n")
    train(_config(data_dir, run, max_steps=4), resume=True)
    steps = [r["step"] for r in _log(run) if r["event"] == "train"]
    assert steps == [1, 2, 3, 4]
    assert any(r["event"] == "log_cut" and r["dropped_records"] == 2 for r in _log(run))


def test_a_run_that_failed_before_its_first_step_can_start_afresh(data_dir, tmp_path, monkeypatch):
    run = tmp_path / "run"
    trainer = Trainer(_config(data_dir, run))
    monkeypatch.setattr(trainer, "_train_step", lambda xyz, gt: (_ for _ in ()).throw(RuntimeError("boom")))
    with pytest.raises(RuntimeError, match="boom"):
        trainer.run()
    assert train(_config(data_dir, run, max_steps=1))["step"] == 1   # only a start record was logged


def test_a_damaged_checkpoint_index_is_named(tmp_path):
    directory = tmp_path / "last"
    directory.mkdir()
    (directory / "index.json").write_text('{"format": "msecnet')
    with pytest.raises(ValueError, match="index.json is damaged"):
        ckpt.read_index(str(directory))


def test_no_checkpoint_holds_the_weights_of_a_non_finite_loss(data_dir, tmp_path, monkeypatch):
    """The clock may save between log steps: the loss since the last log step is checked first."""
    run = tmp_path / "run"
    trainer = Trainer(_config(data_dir, run, log_every=100, checkpoint_minutes=0.0))
    step = trainer._train_step
    monkeypatch.setattr(trainer, "_train_step", lambda xyz, gt: step(xyz, gt) if trainer.step < 2
                        else torch.tensor(float("nan"), dtype=torch.float64))
    with pytest.raises(FloatingPointError, match="step 3"):
        trainer.run()
    assert ckpt.read_index(os.path.join(run, "checkpoints", "last"))["step"] == 2


def test_torn_and_blank_log_lines_neither_block_resume_nor_a_fresh_start(data_dir, tmp_path):
    run = tmp_path / "run"
    train(_config(data_dir, run, max_steps=2))
    with open(os.path.join(run, "log.jsonl"), "a") as f:
        f.write('\n{"event": "train", "step": 3, "lo')                  # a blank line, then a killed write
    assert train(_config(data_dir, run, max_steps=3), resume=True)["step"] == 3
    assert all(line.strip() for line in open(os.path.join(run, "log.jsonl")))
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    (fresh / "log.jsonl").write_text('{"event": "start", "st')            # a start torn by a kill
    assert train(_config(data_dir, fresh, max_steps=1))["step"] == 1
    lines = (fresh / "log.jsonl").read_text().splitlines()
    assert json.loads(lines[1])["event"] == "start"                       # its own start record, whole


def test_an_ignored_signal_stays_ignored(data_dir, tmp_path, monkeypatch):
    """A background job of a non-interactive shell ignores SIGINT: training must not stop on it."""
    import signal
    monkeypatch.setattr(signal, "getsignal", lambda s: signal.SIG_IGN if s == signal.SIGINT else signal.SIG_DFL)
    installed = {}
    monkeypatch.setattr(signal, "signal", lambda s, h: installed.__setitem__(s, h))
    train(_config(data_dir, tmp_path / "run", max_steps=1))
    assert signal.SIGINT not in installed and signal.SIGTERM in installed


def test_resuming_a_run_of_raw_float32_clouds_says_it_is_not_bit_identical(data_dir, tmp_path, capsys):
    run = tmp_path / "run"
    train(_config(data_dir, run, max_steps=1))
    state = ckpt.load_checkpoint(os.path.join(run, "checkpoints", "last"))
    del state["data"]["points_normalised"]                            # as the runs of older versions
    ckpt.save_checkpoint(os.path.join(run, "checkpoints", "last"), state, SHARD,
                         meta={"train_config": state["train_config"]})
    capsys.readouterr()
    train(_config(data_dir, run, max_steps=2), resume=True)
    assert "not bit-identical" in capsys.readouterr().err


def test_numpy_seeds_and_minutes_are_taken(data_dir, tmp_path):
    config = _config(data_dir, tmp_path / "run", seed=np.int64(3), time_limit=np.float32(1.5))
    assert type(config.seed) is int and config.seed == 3 and type(config.time_limit) is float


def test_weights_gone_non_finite_behind_a_finite_loss_are_never_saved(data_dir, tmp_path, monkeypatch):
    run = tmp_path / "run"
    trainer = Trainer(_config(data_dir, run, max_steps=3, checkpoint_minutes=0.0))
    step = trainer._train_step

    def overflowing_at_step_2(xyz, gt):
        loss = step(xyz, gt)
        if trainer.step == 1:
            with torch.no_grad():
                next(trainer.model.parameters()).fill_(float("inf"))
        return loss

    monkeypatch.setattr(trainer, "_train_step", overflowing_at_step_2)
    with pytest.raises(FloatingPointError, match="weights hold NaN or Inf at step 2"):
        trainer.run()
    assert ckpt.read_index(os.path.join(run, "checkpoints", "last"))["step"] == 1
