"""Training: one step lowers the loss, resume equals an uninterrupted run, and a torchrun job
of two CPU processes on gloo trains with one stage per step."""

import json
import os
import shutil
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch

from p2v_vae.blocks import cut_blocks, read_tokens
from p2v_vae.model import PyramidVAE
from p2v_vae.train import TrainConfig, checkpoints, choose_stage, cosine_lr, load_model, train, train_step

TINY = dict(encoder_widths=(2, 3, 4, 5), decoder_widths=(6, 5, 4, 3), latent_channels=2)


def tiny_config(train_paths, **kw) -> TrainConfig:
    base = dict(
        train=[str(p) for p in train_paths],
        blocks_per_axis=16,
        epochs=2,
        batch_size=1,
        block_batch=2,
        lr=1e-3,
        log_every=1,
        **TINY,
    )
    base.update(kw)
    return TrainConfig(**base)


def shape_folder(tmp_path, pivot_files, pyramid_file):
    """Two shapes: the three single-level spheres (one stem) and the pyramid sphere."""
    d = tmp_path / "data"
    d.mkdir()
    for f in [*pivot_files, pyramid_file]:
        shutil.copy(f, d / f.name)
    return d


def test_one_step_lowers_the_loss_on_a_fixed_batch(pyramid_file):
    torch.manual_seed(0)
    cfg = tiny_config([pyramid_file])
    model = PyramidVAE(cfg.model_config())
    blocks = cut_blocks(read_tokens(pyramid_file))
    x = torch.from_numpy(blocks.dense(blocks.with_res(8)))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    torch.manual_seed(1)
    before, _ = train_step(model, opt, sched, x, 8, cfg)
    torch.manual_seed(1)
    after, _ = train_step(model, opt, sched, x, 8, cfg)
    assert after["loss"] < before["loss"]


def test_stage_sampling_is_5_3_2_and_the_schedule_cosine():
    cfg = TrainConfig()
    draws = np.array([choose_stage(cfg, [32, 16, 8], s) for s in range(4000)])
    share = [np.mean(draws == r) for r in (32, 16, 8)]
    # 4000 draws: the standard error of a share is at most 0.008; allow 4 of them.
    assert np.allclose(share, [0.5, 0.3, 0.2], atol=0.032)
    assert set(choose_stage(cfg, [16], s) for s in range(50)) == {16}
    assert cosine_lr(0, 100) == 1.0 and abs(cosine_lr(50, 100) - 0.5) < 1e-12 and cosine_lr(100, 100) == 0.0


def test_resumed_run_equals_uninterrupted_run(tmp_path, pivot_files, pyramid_file):
    data = shape_folder(tmp_path, pivot_files, pyramid_file)
    cfg = tiny_config([data], val=[str(pyramid_file)], val_blocks=2, val_every_epochs=1, checkpoint_every=2)
    train(cfg, tmp_path / "a", max_steps=4)
    train(cfg, tmp_path / "b", max_steps=2)
    train(cfg, tmp_path / "b", max_steps=4)
    a, b = load_model(checkpoints(tmp_path / "a")[-1])[0], load_model(checkpoints(tmp_path / "b")[-1])[0]
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(pa, pb), name
    log = [json.loads(l) for l in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4]
    assert {r["stage"] for r in log} <= {32, 16, 8}
    val = [json.loads(l) for l in (tmp_path / "a" / "val.jsonl").read_text().splitlines()]
    assert val and {"overall", "32", "16", "8"} <= set(val[-1])
    assert (tmp_path / "a" / "loss.png").stat().st_size > 0


def test_init_starts_from_another_runs_weights_on_8_voxel_blocks(tmp_path, pivot_files):
    """--init loads only the weights (step 0, new schedule); --block-size 8 cuts all three files."""
    first = tiny_config(pivot_files, blocks_per_axis=None, block_size=8, stages=(8,), stage_weights=(1.0,))
    train(first, tmp_path / "a", max_steps=2)
    init = checkpoints(tmp_path / "a")[-1]
    # lr 0: the fine-tuned weights stay those of the checkpoint.
    tuned = TrainConfig(**{**first.__dict__, "init": str(init), "lr": 0.0})
    train(tuned, tmp_path / "b", max_steps=1)
    log = [json.loads(l) for l in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1] and log[0]["stage"] == 8
    a, b = load_model(init)[0], load_model(checkpoints(tmp_path / "b")[-1])[0]
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(pa, pb), name


def test_each_stage_draws_its_own_block_batch(tmp_path, pivot_files, pyramid_file):
    """--stage-block-batch: a step of stage R trains on that stage's count of blocks."""
    data = shape_folder(tmp_path, pivot_files, pyramid_file)
    cfg = tiny_config([data], epochs=12, batch_size=2, stage_block_batch=(1, 2, 3))
    assert [cfg.blocks_per_step(r) for r in (32, 16, 8)] == [1, 2, 3]
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    train(cfg, tmp_path / "run", max_steps=12)
    log = [json.loads(l) for l in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert {r["stage"] for r in log} == {32, 16, 8}, "12 steps at 5:3:2 draw every stage"
    for r in log:
        assert r["blocks"] == cfg.blocks_per_step(r["stage"]), r


def test_init_from_an_exported_model_loads_its_stages_and_leaves_the_others_fresh(tmp_path):
    """A stage-8 export starts a three-stage run: its trunk, the input branch and head of 8
    loaded, the other stages' branches fresh; a network of other shapes is refused."""
    from p2v_vae.export import export_model
    from p2v_vae.model import ModelConfig
    from p2v_vae.train import init_weights

    torch.manual_seed(5)
    src = PyramidVAE(ModelConfig(**TINY))
    export_model(src, tmp_path / "m8", [8])
    torch.manual_seed(6)
    dst = PyramidVAE(ModelConfig(**TINY))
    fresh = dict(dst.state_dict())
    missing = init_weights(dst, tmp_path / "m8", "cpu", verbose=False)
    got, want = dst.state_dict(), src.state_dict()
    assert "encoder.inputs.32.weight" in missing and "decoder.heads.32.0.norm.weight" in missing
    for name in ("encoder.inputs.8.weight", "encoder.middle.0.conv1.weight", "decoder.heads.8.2.weight"):
        assert name not in missing and torch.equal(got[name], want[name]), name
    for name in missing:
        assert torch.equal(got[name], fresh[name]), name
    other = PyramidVAE(ModelConfig(**{**TINY, "latent_channels": 3}))
    with pytest.raises(ValueError, match="this network's"):
        init_weights(other, tmp_path / "m8", "cpu", verbose=False)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_torchrun_two_cpu_processes_on_gloo(tmp_path, pivot_files, pyramid_file):
    data = shape_folder(tmp_path, pivot_files, pyramid_file)
    out = tmp_path / "ddp"
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
        "--master_addr", "127.0.0.1", "--master_port", str(free_port()),
        "-m", "p2v_vae", "train", "--train", str(data), "--out", str(out),
        "--blocks-per-axis", "16", "--widths", "2,3,4,5", "--decoder-widths", "6,5,4,3",
        "--latent-channels", "2", "--epochs", "3", "--batch-size", "1", "--block-batch", "2",
        "--lr", "1e-3", "--threads", "1",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    log = [json.loads(l) for l in (out / "log.jsonl").read_text().splitlines()]
    cfg = TrainConfig.from_dict(json.loads((out / "config.json").read_text()))
    # Two shapes, two processes, one shape each per step: one step per epoch.
    assert [r["step"] for r in log] == [1, 2, 3]
    assert all(r["processes"] == 2 for r in log)
    assert [r["stage"] for r in log] == [choose_stage(cfg, [32, 16, 8], s) for s in range(3)]
    model, ck = load_model(checkpoints(out)[-1])
    assert ck["step"] == 3
