"""Scaling out (neurocs.train.collective, neurocs.run.launch, the neurocs.run.distributed worker): DDP training of stages 1 and 3, frame shards of stages 2 and 4.

Multi-process tests start real processes with torchrun's environment variables (RANK, WORLD_SIZE,
LOCAL_RANK, MASTER_ADDR=127.0.0.1, a free MASTER_PORT) and join a gloo group over loopback; the worker is
this file run as a script (``python tests/test_distributed.py '<json job>'``).

Tolerances (measured on the 2-core CPU machine; see docs/SCALING.md):
* stage 1, 2 ranks vs 1 process, same global batch: the same samples and the same loss formula; only the
  order of floating-point sums differs (per-rank partial sums, the gradient all-reduce), so losses agree
  to ~1e-6 relative over the first steps; we allow 1e-4 (Adam divides by sqrt(v), which amplifies
  rounding where v is tiny).
* stage 3, 2 ranks vs the same per-shard computation in one process: ~1e-6 (same reasons). Against a
  plain single process it is NOT exact, for two documented reasons: on CPU torch has no SyncBatchNorm, so
  BatchNorm normalizes over each rank's half batch; and the in-loop PnP draws its random proposals per
  rank's rows. The gap is bounded loosely (first-epoch losses within 10 %).
* stages 2 and 4: sharded outputs equal unsharded ones exactly (every HDF5 dataset and attribute; result
  files byte for byte; eval.json equal).
"""
from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

from neurocs.train import collective as D  # noqa: E402
from neurocs.utils import seeds  # noqa: E402
from neurocs.run.config import load_config  # noqa: E402
from neurocs.run.launch import torchrun_command  # noqa: E402
from neurocs.run.pipeline import DataSource, StageContext  # noqa: E402

# The tiny stage-1 configuration of tests/test_stage1_driver.py, with 4 instances per step (2 per rank).
TINY1 = ["stage1.levels=[4, 8]", "stage1.num_bases=2", "stage1.hidden=16", "stage1.encoder_width=8",
         "stage1.crop_size=16", "stage1.ray_max_side=16", "stage1.n_samples=8", "stage1.rays_per_instance=16",
         "stage1.instances_per_batch=5", "stage1.prior_points=32", "stage1.steps=6", "stage1.log_every=1",
         "stage1.checkpoint_every=3", "stage1.preview_instances=1", "stage1.mesh_instances=0",
         "stage1.mesh_resolution=8", "stage1.mesh_threshold=0.5", "stage1.eval_instances=2",
         "stage1.eval_n_samples=8", "run.progress=false", "run.device=cpu"]
TINY3 = ["run.device=cpu", "run.progress=false", "stage3.crop_size=32", "stage3.batch_size=8",
         "stage3.decoder_channels=32", "stage3.score_channels=32", "stage3.bf16=false", "stage3.epochs=1",
         "stage3.prefetch=0"]
TINY2 = ["run.device=cpu", "run.progress=false", "stage2.map_size=16", "stage2.n_samples=8",
         "stage2.batch_instances=2", "stage2.panels=0", "stage2.splits=[train, val]"]
TINY4 = ["run.device=cpu", "run.progress=false", "stage4.pictures=1", "stage4.fg_threshold=0.3",
         "stage4.splits=[train, val]"]


# ----------------------------------------------------------------------------------------------------
# launching workers
# ----------------------------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(world: int, job: dict, timeout: float = 300.0) -> None:
    """Run ``job`` in ``world`` processes joined by a gloo group on loopback (torchrun's variables)."""
    port = _free_port()
    procs = []
    for rank in range(world):
        env = dict(os.environ, MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                   WORLD_SIZE=str(world), LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world), OMP_NUM_THREADS="1",
                   PYTHONPATH=os.pathsep.join([str(REPO), str(HERE), os.environ.get("PYTHONPATH", "")]))
        procs.append(subprocess.Popen([sys.executable, str(Path(__file__).resolve()), json.dumps(job)], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    outs = []
    try:
        for p in procs:
            out, _ = p.communicate(timeout=timeout)
            outs.append(out)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for r, (p, out) in enumerate(zip(procs, outs)):
        assert p.returncode == 0, f"rank {r} failed ({p.returncode}):\n{out[-4000:]}"


def _worker(job: dict) -> None:
    """One rank: join the group, run the job's stage with ctx.shard = this rank."""
    torch.set_num_threads(1)
    shard = D.init_from_env("cpu")
    assert shard.group and shard.count == int(os.environ["WORLD_SIZE"])
    try:
        cfg = load_config(None, job["overrides"])
        data = DataSource(Path(job["root"]), Path(job["root"]) / "detections", "t", job.get("synthetic", True))
        inputs = {k: Path(v) for k, v in job.get("inputs", {}).items()}
        kind = job["kind"]
        if kind == "stage3":
            from stage3_student.data import ImageCache, LabelSet
            from stage3_student.driver import train_student
            L = LabelSet.load(Path(job["labels"]))
            imgs = ImageCache(Path(job["root"]) / "training" / "image_2", L.frame_id)
            train_student(cfg.stage3, L, imgs, Path(job["work"]), seed=cfg.run.seed, shard=shard)
        else:
            mod = {"stage1": "stage1_shape", "stage2": "stage2_labels", "stage4": "stage4_localize"}[kind]
            import importlib
            drv = importlib.import_module(f"{mod}.driver")
            sec = getattr(cfg, drv.STAGE.section)
            drv.STAGE.run(StageContext(cfg=cfg, section=sec, data=data, inputs=inputs, work_dir=Path(job["work"]),
                                       key="test", device="cpu", progress=False, shard=shard))
        D.barrier(shard)
    finally:
        torch.distributed.destroy_process_group()


# ----------------------------------------------------------------------------------------------------
# fixtures
# ----------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """A 4-frame synthetic world at <data root>/<identity>, so the pipeline finds it without generating."""
    from neurocs.synth import generate_world, world_identity
    scfg = dataclasses.replace(load_config(None).synth, frames=4)
    root = tmp_path_factory.mktemp("dist_data") / world_identity(scfg)
    generate_world(scfg, root, progress=False)
    return root


@pytest.fixture(scope="module")
def box_world(tmp_path_factory):
    from box_world import write_label_h5, write_world
    root = tmp_path_factory.mktemp("dist_boxworld")
    w = write_world(root, 8, cars_per_frame=3, width=320, height=128, seed=3, val_frames=0)
    lab = root / "labels"
    lab.mkdir()
    n = write_label_h5(lab / "labels_train.h5", root, w, sorted(w), "train", map_size=48)
    assert n >= 16
    return root, lab


# ----------------------------------------------------------------------------------------------------
# pure helpers
# ----------------------------------------------------------------------------------------------------
def test_shard_range_tiles_in_order():
    for n in (0, 1, 5, 7, 64):
        for c in (1, 2, 3, 8):
            blocks = [D.shard_range(n, i, c) for i in range(c)]
            assert blocks[0][0] == 0 and blocks[-1][1] == n
            assert all(a[1] == b[0] for a, b in zip(blocks, blocks[1:]))
            sizes = [b - a for a, b in blocks]
            assert max(sizes) - min(sizes) <= 1
    assert D.shard_range(5, 0, 2) == (0, 2) and D.shard_range(5, 1, 2) == (2, 5)   # 5*1//2 = 2
    assert D.parse_shard("1/4") == D.Shard(1, 4, False)
    for bad in ("4/4", "1", "a/b", "-1/2"):
        with pytest.raises(ValueError):
            D.parse_shard(bad)


def test_process_threads_share_the_cores_of_a_node(monkeypatch):
    from neurocs.train.collective import Shard, process_threads
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    assert process_threads(2, Shard()) == 2                      # not under torchrun: the whole count
    assert process_threads(2, Shard(0, 2, True)) == 1            # 2 threads shared by 2 processes
    assert process_threads(7, Shard(1, 4, True)) == 3
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "8")
    assert process_threads(2, Shard(3, 8, True)) == 1            # never below one
    assert process_threads(0, Shard()) == (os.cpu_count() or 1)  # 0 = every core


def test_apply_threads_sets_torch_numba_and_opencv():
    """In a fresh process (numba's OpenMP pool not started yet: starting it resets the OpenMP thread
    count that torch reads, which made 2-process DDP on 2 cores run 4 busy threads)."""
    pytest.importorskip("numba")
    code = ("import numpy as np, torch, cv2, numba\n"
            "torch.get_num_threads()\n"
            "from neurocs.train.collective import apply_threads\n"
            "apply_threads(1)\n"
            "f = numba.njit(parallel=True)(lambda a: a.sum())\n"
            "assert f(np.ones(64)) == 64.0\n"
            "print(torch.get_num_threads(), numba.get_num_threads(), cv2.getNumThreads())\n")
    env = dict(os.environ, NUMBA_NUM_THREADS="2", OMP_NUM_THREADS="2")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.split() == ["1", "1", "1"], out.stdout + out.stderr


def test_torchrun_command_and_print_command(tmp_path):
    from click.testing import CliRunner
    from neurocs.run.cli import main
    cmd = torchrun_command(4, ["run", "--stages", "1"])
    assert cmd == ["torchrun", "--standalone", "--nnodes=1", "--nproc_per_node=4", "-m", "neurocs.run.distributed",
                   "run", "--stages", "1"]
    multi = torchrun_command(8, ["run"], nnodes=2, rdzv_endpoint="node0:29400")
    assert "--nnodes=2" in multi and "--rdzv_endpoint=node0:29400" in multi and "--rdzv_backend=c10d" in multi
    with pytest.raises(ValueError, match="rendezvous"):
        torchrun_command(8, ["run"], nnodes=2)
    cfg = tmp_path / "p.yaml"
    cfg.write_text("run:\n  name: x\n")
    r = CliRunner().invoke(main, ["--config", str(cfg), "--set", "stage1.steps=5", "run", "--stages", "1",
                                  "--nproc", "2", "--print-command", "--set", "run.seed=3"])
    assert r.exit_code == 0, r.output
    assert r.output.strip() == (f"torchrun --standalone --nnodes=1 --nproc_per_node=2 -m neurocs.run.distributed "
                                f"--config {cfg.resolve()} --set stage1.steps=5 run --stages 1 --set run.seed=3")


# ----------------------------------------------------------------------------------------------------
# stage 1: DDP
# ----------------------------------------------------------------------------------------------------
def _jsonl(p: Path) -> list[dict]:
    return [json.loads(s) for s in p.read_text().splitlines() if s.strip()]


def _stage1_reference_step(model, bank, w, sec, generator):
    """The step written out directly from its parts, drawing from the generator where they draw:
    randperm, ray sampling, z noise inside ShapeModel.encode, prior points, offsets inside the renderer;
    losses from stage1_shape.losses (the reference the one training path must reproduce)."""
    from stage1_shape import losses as L
    from stage1_shape import train as T
    I = min(sec.instances_per_batch, bank.num_instances)
    inst = torch.randperm(bank.num_instances, generator=generator)[:I]
    pix = T.sample_rays(bank, inst, sec.rays_per_instance, generator)
    lat = model.encode(bank.crops[inst], sample=True, generator=generator)
    prior = L.random_cube_points(I, sec.prior_points, generator=generator)
    origins = bank.origin[inst][:, None, :].expand(I, sec.rays_per_instance, 3)
    out, sigma = T.render_with_points(model, lat, origins, bank.dirs[pix], sec.n_samples, generator, bank.hq[inst],
                                      prior)
    occ = bank.occ[pix]
    terms = {"occ": L.occupancy_loss(out.occupancy, occ), "rgb": L.rgb_loss(out.rgb, bank.rgb[pix], occ == 1),
             "kl": L.kl_loss(lat.mu_shape, lat.logvar_shape) + L.kl_loss(lat.mu_color, lat.logvar_color),
             "prior": L.dense_prior_loss(sigma, sec.prior_d)}
    return sum(getattr(w, k) * v for k, v in terms.items()), terms


def test_stage1_one_process_step_equals_the_reference_and_two_shares_sum_to_it(world):
    """The one training path for a world of one reproduces the step written out from its parts bit for
    bit; the shares of a world of two (computed here in one process, no DDP) sum to the same terms."""
    from stage1_shape import driver as S1
    from stage1_shape import train as T
    from neurocs.data.dataset import KittiDataset
    cfg = load_config(None, TINY1)
    sec = cfg.stage1
    ds = KittiDataset(world, "train", cfg.dataset, load_lidar=False, load_depth=False, synthetic=True)
    recs, _ = S1.extract_records(ds, sec, False, "t")
    bank = T.pack_bank(recs, "cpu", use_lidar=False, use_depth=False)
    w = S1.section_loss_weights(sec)
    model = S1.build_model(sec, 0)
    kw = dict(instances_per_batch=sec.instances_per_batch, rays_per_instance=sec.rays_per_instance,
              prior_points=sec.prior_points)
    ref_loss, ref_terms = _stage1_reference_step(model, bank, w, sec, torch.Generator().manual_seed(5))
    a = T.training_step(model, bank, w, n_samples=sec.n_samples, prior_d=sec.prior_d,
                        generator=torch.Generator().manual_seed(5), **kw)
    assert tuple(a.terms) == ("occ", "rgb", "kl", "prior")
    for k, v in ref_terms.items():
        assert a.terms[k] == float(v), (k, a.terms[k], float(v))
    assert float(a.loss) == float(ref_loss)
    g1 = torch.autograd.grad(ref_loss, list(model.parameters()), allow_unused=True)
    g2 = torch.autograd.grad(a.loss, list(model.parameters()), allow_unused=True)
    for x, y in zip(g1, g2):
        assert (x is None) == (y is None)
        if x is not None:
            assert torch.equal(x, y)
    core = T.ShardStep(model, w, sec.n_samples, sec.prior_d, 2)
    shares = [T.training_step_shard(core, core, bank, generator=torch.Generator().manual_seed(5), rank=r, **kw)[1]
              for r in range(2)]
    total = (shares[0] + shares[1]).double()
    assert float(total[0]) == pytest.approx(float(ref_loss), rel=1e-6)
    for j, k in enumerate(core.names):
        assert float(total[1 + j]) == pytest.approx(float(ref_terms[k]), rel=1e-6), k


def test_stage1_two_ranks_match_one_process(world, tmp_path):
    from stage1_shape import driver as S1
    cfg = load_config(None, TINY1)
    one = tmp_path / "one"
    one.mkdir()
    torch.set_num_threads(1)
    S1.run(StageContext(cfg=cfg, section=cfg.stage1, data=DataSource(world, world / "detections", "t", True),
                        inputs={}, work_dir=one, key="t", device="cpu", progress=False))
    two = tmp_path / "two"
    two.mkdir()
    launch(2, {"kind": "stage1", "root": str(world), "work": str(two), "overrides": TINY1})
    a, b = _jsonl(one / S1.METRICS), _jsonl(two / S1.METRICS)
    a = [r for r in a if "loss" in r]
    b = [r for r in b if "loss" in r]
    assert [r["step"] for r in a] == [r["step"] for r in b] == list(range(1, 7))
    worst = 0.0
    for ra, rb in zip(a, b):
        for k in ("loss", "occ", "rgb", "kl", "prior"):
            worst = max(worst, abs(ra[k] - rb[k]) / max(abs(ra[k]), 1e-12))
            assert rb[k] == pytest.approx(ra[k], rel=1e-4), (ra["step"], k, ra[k], rb[k])
    print(f"stage1: worst relative loss difference over 6 steps, 2 ranks vs 1: {worst:.2e}")
    from stage1_shape.checkpoint import load_shape_model
    m1, _ = load_shape_model(one / "model.pt", "cpu")
    m2, _ = load_shape_model(two / "model.pt", "cpu")
    for (k, x), (_, y) in zip(m1.state_dict().items(), m2.state_dict().items()):
        torch.testing.assert_close(x, y, rtol=1e-3, atol=1e-5, msg=lambda s: f"{k}: {s}")


# ----------------------------------------------------------------------------------------------------
# stage 3: DDP
# ----------------------------------------------------------------------------------------------------
def _reference_per_shard_epoch(sec, labels, images, world_size: int, seed: int = 0) -> tuple[dict, dict]:
    """One epoch in one process doing what world_size DDP ranks do: each global batch split into the ranks'
    rows, each row block through ShardLoss (its own BatchNorm statistics, its own PnP generator), the
    shares summed, one optimizer step. Returns (epoch means of the 5 terms, final state dict)."""
    from stage3_student.data import Batch, BatchLoader, CropParams
    from stage3_student.driver import ShardLoss, build_student, lr_factor, make_optimizer, pnp_options
    torch.manual_seed(seeds.stage3_init_seed(seed))
    model = build_student(sec).to(memory_format=torch.channels_last)
    opt = make_optimizer(model, sec)
    steps = max(1, len(labels) // sec.batch_size)
    loader = BatchLoader(images, labels, CropParams.from_config(sec, augment=True), sec.batch_size, seed=seed,
                         epoch=0, augment=True, drop_last=True, prefetch=0)
    rng = seeds.rng(seed, 0, 11)
    gens = [torch.Generator().manual_seed(seeds.stage3_pnp_seed(seed, 0, r)) for r in range(world_size)]
    core = ShardLoss(model, sec, pnp_options(sec), 1)
    sums = np.zeros(5)
    for k, batch in enumerate(loader):
        for g in opt.param_groups:
            g["lr"] = sec.lr * lr_factor(k, steps * sec.epochs, sec.warmup_frac)
        G = len(batch)
        normals = rng.standard_normal((G, 3))
        valid = float(batch.nocs_valid.sum())
        dens = torch.tensor([G * batch.mask.shape[1] * batch.mask.shape[2], max(valid, 1.0), max(valid, 1.0), float(G)])
        total, shares = 0.0, torch.zeros(5, dtype=torch.float64)
        for r in range(world_size):
            a, b = D.shard_range(G, r, world_size)
            part = Batch(**{f: getattr(batch, f)[a:b] for f in batch.__dataclass_fields__})
            loss, share = core(part, normals[a:b], gens[r], dens)
            total = total + loss
            shares += share.double()
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        sums += shares.numpy()
    avg = sums / len(loader)
    return dict(zip(("loss", "mask", "nocs", "unc", "score"), avg.tolist())), model.state_dict()


def test_stage3_two_ranks_match_per_shard_reference_and_approach_one_process(box_world, tmp_path):
    from stage3_student.data import ImageCache, LabelSet
    from stage3_student.driver import train_student
    root, lab = box_world
    cfg = load_config(None, TINY3)
    sec = cfg.stage3
    L = LabelSet.load(lab / "labels_train.h5")
    imgs = ImageCache(root / "training" / "image_2", L.frame_id)
    work = tmp_path / "two"
    work.mkdir()
    launch(2, {"kind": "stage3", "root": str(root), "work": str(work), "labels": str(lab / "labels_train.h5"),
               "overrides": TINY3, "synthetic": False})
    ddp = _jsonl(work / "metrics.jsonl")[0]
    assert ddp["processes"] == 2
    torch.set_num_threads(1)
    ref, ref_state = _reference_per_shard_epoch(sec, L, imgs, 2)
    for k in ref:
        assert ddp[k] == pytest.approx(ref[k], rel=1e-4, abs=1e-7), (k, ddp[k], ref[k])
    print("stage3: epoch terms, 2 ranks vs per-shard reference, relative difference:",
          {k: f"{abs(ddp[k] - ref[k]) / max(abs(ref[k]), 1e-12):.1e}" for k in ref})
    # weights after the epoch: Adam's normalized step turns rounding in near-zero gradients into changes of
    # up to lr per step, so single elements may differ by ~1e-5; the bulk must agree to float rounding
    state = torch.load(work / "checkpoint.pt", map_location="cpu", weights_only=True)["model"]
    diffs = torch.cat([(state[k] - v).abs().flatten() for k, v in ref_state.items()
                       if v.is_floating_point() and "running" not in k])     # running BN stats: DDP keeps rank 0's
    off = float((diffs > 1e-5).double().mean())
    print(f"stage3: weights vs per-shard reference: max |diff| {float(diffs.max()):.2e}, "
          f"fraction > 1e-6: {float((diffs > 1e-6).double().mean()):.2e}, > 1e-5: {off:.2e}")
    assert off < 1e-3 and float(diffs.max()) < 10 * sec.lr
    one = train_student(sec, L, imgs, tmp_path / "one", seed=cfg.run.seed).history[0]
    gaps = {k: abs(one[k] - ddp[k]) / abs(one[k]) for k in ("loss", "mask", "nocs", "unc")}
    print(f"stage3: 2 ranks vs 1 process, relative epoch-loss gaps (BatchNorm per rank, PnP per rank): {gaps}")
    assert gaps["loss"] < 0.10 and gaps["mask"] < 0.10 and gaps["nocs"] < 0.10, gaps


# ----------------------------------------------------------------------------------------------------
# stage 2: frame shards
# ----------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def shape_model(world, tmp_path_factory) -> Path:
    """An untrained tiny stage-1 model (labels render whatever it is)."""
    from stage1_shape.checkpoint import save_shape_model
    from stage1_shape.driver import build_model
    sec = load_config(None, TINY1).stage1
    d = tmp_path_factory.mktemp("s1")
    save_shape_model(d / "model.pt", build_model(sec, 0), {"crop_size": sec.crop_size, "box_enlarge": sec.box_enlarge})
    return d


def _stage2(world, s1, work, shard=D.Shard()):
    from stage2_labels import driver as S2
    cfg = load_config(None, TINY2)
    work.mkdir(exist_ok=True)
    return S2.run(StageContext(cfg=cfg, section=cfg.stage2, data=DataSource(world, world / "detections", "t", False),
                               inputs={"stage1_shape": s1}, work_dir=work, key="t", device="cpu", progress=False,
                               shard=shard))


def assert_same_label_file(a: Path, b: Path) -> None:
    import h5py
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        assert set(fa.keys()) == set(fb.keys())
        for k in fa.keys():
            x, y = fa[k][...], fb[k][...]
            assert x.dtype == y.dtype and x.shape == y.shape, k
            assert np.array_equal(x, y), f"{a.name}: dataset {k} differs"
        ax, ay = dict(fa.attrs), dict(fb.attrs)
        assert ax.keys() == ay.keys()
        for k in ax:
            assert np.array_equal(np.asarray(ax[k]), np.asarray(ay[k])), f"attribute {k} differs"


def test_stage2_shards_merge_to_the_unsharded_file(world, shape_model, tmp_path):
    from stage2_labels.render_labels import shard_files
    _stage2(world, shape_model, tmp_path / "one")
    # independent --shard parts into one folder, then a run without shard merges them
    ind = tmp_path / "ind"
    m0 = _stage2(world, shape_model, ind, D.Shard(0, 3, False))
    assert m0["shard"] == "0/3" and not (ind / "labels_train.h5").exists()
    assert [p.name for p in shard_files(ind / "labels_train.h5")] == ["labels_train.h5.shard-0-of-3"]
    _stage2(world, shape_model, ind, D.Shard(2, 3, False))
    m = _stage2(world, shape_model, ind)            # merges parts 0 and 2, renders part 1's batches itself
    n = m["splits"]["train"]["instances"]
    B = load_config(None, TINY2).stage2.batch_instances
    lo, hi = D.shard_range(-(-n // B), 1, 3)        # the batches of part 1
    assert m["splits"]["train"]["merged_parts"] == 2
    assert m["splits"]["train"]["rendered_after_merge"] == max(0, min(hi * B, n) - lo * B)
    assert not shard_files(ind / "labels_train.h5")
    # torchrun ranks
    grp = tmp_path / "grp"
    grp.mkdir()
    launch(2, {"kind": "stage2", "root": str(world), "work": str(grp), "overrides": TINY2, "synthetic": False,
               "inputs": {"stage1_shape": str(shape_model)}})
    for split in ("train", "val"):
        assert_same_label_file(tmp_path / "one" / f"labels_{split}.h5", ind / f"labels_{split}.h5")
        assert_same_label_file(tmp_path / "one" / f"labels_{split}.h5", grp / f"labels_{split}.h5")
        assert not shard_files(grp / f"labels_{split}.h5")


def test_pipeline_shards_keep_the_key_and_publish_once(world, tmp_path):
    """run_pipeline with independent shards publishes nothing; the merging run publishes the same artifact
    (same key) as an unsharded run. (Lidar labels: no stage 1 needed.)"""
    from neurocs.run.pipeline import run_pipeline
    base = [f"run.runs_dir={tmp_path / 'runs'}", f"dataset.root={world.parent}", "synth.frames=4",
            "stage2.label_source=lidar", *TINY2]
    cfg_a = load_config(None, base + ["run.name=a"])
    cfg_b = load_config(None, base + ["run.name=b"])
    ra = run_pipeline(cfg_a, "2", log=lambda s: None)
    rb0 = run_pipeline(cfg_b, "2", shard=D.Shard(0, 2, False), log=lambda s: None)
    assert rb0[0].ran and not (tmp_path / "runs/b/stage2_labels" / rb0[0].key).exists()
    run_pipeline(cfg_b, "2", shard=D.Shard(1, 2, False), log=lambda s: None)
    rb = run_pipeline(cfg_b, "2", log=lambda s: None)
    assert ra[0].key == rb0[0].key == rb[0].key
    for split in ("train", "val"):
        assert_same_label_file(ra[0].path / f"labels_{split}.h5", rb[0].path / f"labels_{split}.h5")
    with pytest.raises(Exception, match="torchrun"):
        run_pipeline(load_config(None, base + ["run.name=c"]), "1", shard=D.Shard(0, 2, False), log=lambda s: None)


def test_cli_nproc_launches_torchrun_and_publishes_the_same_artifact(world, tmp_path):
    """`neurocs-pipeline run --stages 2 --nproc 2` spawns torchrun; rank 0 publishes under the key of an
    unsharded run (the key does not depend on the number of processes) the same label files."""
    from neurocs.run.pipeline import run_pipeline
    base = [f"run.runs_dir={tmp_path / 'runs'}", f"dataset.root={world.parent}", "synth.frames=4",
            "stage2.label_source=lidar", "run.num_threads=1", *TINY2]
    ra = run_pipeline(load_config(None, base + ["run.name=a"]), "2", log=lambda s: None)
    args = [sys.executable, "-m", "neurocs.run.cli"]
    for ov in base + ["run.name=b"]:
        args += ["--set", ov]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run(args + ["run", "--stages", "2", "--nproc", "2"], env=env, capture_output=True, text=True,
                       timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "torchrun" in r.stderr and "on 2 processes" in r.stderr
    pub = tmp_path / "runs" / "b" / "stage2_labels" / ra[0].key
    man = json.loads((pub / "manifest.json").read_text())
    assert man["processes"] == 2 and man["key"] == ra[0].key
    for split in ("train", "val"):
        assert_same_label_file(ra[0].path / f"labels_{split}.h5", pub / f"labels_{split}.h5")


# ----------------------------------------------------------------------------------------------------
# stage 4: frame shards
# ----------------------------------------------------------------------------------------------------
def test_stage4_two_ranks_write_the_same_results(world, tmp_path):
    from stage3_student.model import Student
    from stage4_localize import driver as S4
    torch.manual_seed(0)
    art = tmp_path / "student"
    art.mkdir()
    torch.save(Student(backbone="resnet18", crop_size=32, bf16=False).checkpoint(), art / "model.pt")
    one = tmp_path / "one"
    one.mkdir()
    # the reference is a world of one launched the same way (same process set-up and thread count), so the
    # untrained student's floats match the ranks' and only the sharding differs
    launch(1, {"kind": "stage4", "root": str(world), "work": str(one), "overrides": TINY4,
               "inputs": {"stage3_student": str(art)}})
    two = tmp_path / "two"
    two.mkdir()
    launch(2, {"kind": "stage4", "root": str(world), "work": str(two), "overrides": TINY4,
               "inputs": {"stage3_student": str(art)}})
    # The untrained student's correspondences have no geometry, so an LM that stops at its iteration cap
    # is sensitive to the last ulp of the student's floats, which can differ between the processes: a
    # written 2-decimal field may then move by one unit (measured: one alpha, 2.21 vs 2.22, and the AOS it
    # feeds). So: identical files except for such last-digit steps, identical counts, AP within 0.1.
    files = sorted(p.relative_to(one) for p in one.rglob("*.txt"))
    assert files and files == sorted(p.relative_to(two) for p in two.rglob("*.txt"))
    steps = 0
    for f in files:
        a, b = (one / f).read_text().split("\n"), (two / f).read_text().split("\n")
        assert len(a) == len(b), f
        for la, lb in zip(a, b):
            if la == lb:
                continue
            fa, fb = la.split(), lb.split()
            assert fa[0] == fb[0] and len(fa) == len(fb), (f, la, lb)
            d = np.abs(np.asarray(fa[1:], float) - np.asarray(fb[1:], float))
            assert d.max() <= 0.0100001, (f, la, lb)
            steps += 1
    assert steps <= 3, f"{steps} rows differ in their last digit"
    ea, eb = json.loads((one / "eval.json").read_text()), json.loads((two / "eval.json").read_text())
    for split in ea:
        for name, r in ea[split].items():
            assert r["counts"] == eb[split][name]["counts"], (split, name)
            for m in ("3d", "bev", "aos"):
                for dif in ("easy", "moderate", "hard"):
                    assert r["AP40"][m][dif] == pytest.approx(eb[split][name]["AP40"][m][dif], abs=0.1), (split, name, m)
    assert sorted(p.name for p in (one / "pictures").iterdir()) == sorted(p.name for p in (two / "pictures").iterdir())


if __name__ == "__main__":
    _worker(json.loads(sys.argv[1]))
