"""Scoring latency of the exported GMR detector: numpy runtime vs jitted jax vs ONNX Runtime.

One process, same detector (box-grasp-like shapes: I=4 pose inputs, O=4 outputs in two
modalities, K=3 components), batch 1 (one frame, the robot's case) and batch 1000. Each
figure is the median of `--repeats` timed calls after warm-up (compilation excluded);
the jax figure includes `block_until_ready` and host transfer of the results.

    python benchmarks/deploy.py
    python benchmarks/deploy.py --repeats 500

With ``--fused RUN`` (a run folder), the run's fused detector instead (exported as an
ONNX folder): per-frame latency of ``ivadjax.deploy.FusedRuntime.step`` with its numpy
scoring and with the per-frame graph ``step.onnx`` in ONNX Runtime (the backbone in
ONNX Runtime in both), at a frame without a camera image (GMR + held visual results +
gate + filter) and at a camera frame (also the backbone, the k-NN search and the stage
CNN), the camera frame's breakdown (backbone, k-NN search, stage CNN, and the earlier
float64 search for comparison), against the jax path: the jitted
pieces one frame at a time (``gmm.skill_gmr_detect_all`` on one frame,
``backbone.extract``, ``knn.make_stream_scorer``, ``moe.gate_stream_step``) and
``pipeline.score_run`` on a whole episode, divided by its frames.

    python benchmarks/deploy.py --fused runs/box_grasp
    python benchmarks/deploy.py --fused tiny    # the slow test's tiny run, built first

``--fused tiny`` builds, in a temporary folder, the small three-expert run that
``tests/test_deploy_fused.py`` exports (its ``visual_run``: MobileNetV2 with random
weights at 64x64, GMR, visual k-NN and stage classifier on a few box-grasp episodes).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile

import jax
import numpy as np

from _timing import timed  # benchmarks/_timing.py

from ivadjax import export, gmm
import ivadjax.deploy as deploy


def make_data(n, rng):
    x_in = rng.normal(size=(n, 4))
    w = rng.normal(size=(4, 4))
    x_out = np.tanh(x_in @ w) + 0.1 * rng.normal(size=(n, 4))
    return x_in.astype(np.float32), x_out.astype(np.float32)


def median_time(fn, repeats):
    return statistics.median(timed(fn, repeats, warmup=5)[0])


def fused(run_dir, repeats):
    """Per-frame latency of a run's fused detector: runtime against the jax path."""
    import jax.numpy as jnp

    from ivadjax import knn, moe, pipeline, sim
    from ivadjax.pipeline._experts import get_expert

    run = pipeline.load_run(run_dir)
    visual = "visual_knn" in run.experts
    frames = any(get_expert(n).needs_frames for n in run.experts)
    ep = pipeline.simulate_splits(sim.make_task(run.manifest["task"]), jax.random.key(3),
                                  {"bench": 1}, render=frames, progress=False)["bench"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = export.export_detector(run, os.path.join(tmp, "f"), format="onnx")
        rt = deploy.load(path, backend="numpy")
        rt_onnx = deploy.load(path)  # the per-frame graph step.onnx in ONNX Runtime
        f0, s0, p0 = np.asarray(ep.features[0, 10]), int(ep.skill[0, 10]), float(ep.phase[0, 10])
        img = np.asarray(ep.frames[0, 2]) if frames else None
        for r, name in ((rt, "numpy"), (rt_onnx, "ONNX step graph")):
            r.reset()
            rows.append((f"runtime ({name}) step, no image",
                         median_time(lambda: r.step(f0, None, s0, p0), repeats)))
            if frames:
                rows.append((f"runtime ({name}) step, camera frame",
                             median_time(lambda: r.step(f0, img, s0, p0), repeats)))
        if visual:
            from ivadjax.deploy._fused import two_stage_score

            rows.append(("  of which backbone (ONNX Runtime)",
                         median_time(lambda: rt._backbone(img), repeats)))
            pt, gt = rt._backbone(img)
            rows.append(("  of which k-NN search (numpy, prepared bank)",
                         median_time(lambda: rt._knn_search.score(pt, gt), repeats)))
            v = rt.config["visual_knn"]
            bp = np.asarray(rt._arrays["knn_patches"], np.float64)
            bg = np.asarray(rt._arrays["knn_globals"], np.float64)
            rows.append(("  (before: float64 search, gather per call)", median_time(
                lambda: two_stage_score(bp, bg, pt.astype(np.float64), gt.astype(np.float64),
                                        k=v["k"], top_images=v["top_images"],
                                        refine=v["refine"], grid=tuple(v["grid"])), repeats)))
        if "stage_classifier" in run.experts:
            rows.append(("  of which stage CNN (numpy)",
                         median_time(lambda: rt._stage_net(img, s0), repeats)))
        one = pipeline.take_episodes(ep, [0]).replace(
            features=np.asarray(ep.features)[:, 10:11], phase=np.asarray(ep.phase)[:, 10:11],
            skill=np.asarray(ep.skill)[:, 10:11], label=np.asarray(ep.label)[:, 10:11])
        from ivadjax import gmm

        def jax_gmr():
            out = gmm.skill_gmr_detect_all(run.experts["gmr"], one)
            return jax.block_until_ready(out[0].pred)

        rows.append(("jax: GMR on one frame", median_time(jax_gmr, repeats)))
        gate = run.gate
        state = moe.gate_stream_init(gate)
        e = len(gate.expert_names)
        eps_t = jnp.ones((e,), jnp.float32)
        rows.append(("jax: gate_stream_step", median_time(
            lambda: jax.block_until_ready(moe.gate_stream_step(
                gate, state, eps_t, jnp.float32(p0), jnp.int32(s0))[1]), repeats)))
        if visual:
            bb = run.context.backbone
            rows.append(("jax: backbone.extract, one frame", median_time(
                lambda: jax.block_until_ready(bb.extract(img[None])), repeats)))
            model = run.experts["visual_knn"]
            scorer = knn.make_stream_scorer(model.bank, k=model.k, top_images=model.top_images,
                                            refine=model.refine)
            pt, gt = bb.extract(img[None])
            rows.append(("jax: k-NN stream scorer, one frame", median_time(
                lambda: jax.block_until_ready(scorer(pt[0], gt[0])), repeats)))
        t = ep.num_steps
        whole = median_time(lambda: pipeline.score_run(run, ep), max(3, repeats // 50))
        rows.append((f"jax: score_run on one episode / {t} frames", whole / t))
    print(f"run {run_dir}: experts {list(run.experts)}; device {jax.devices()[0].platform}, "
          f"{os.cpu_count()} cores; median of {repeats} calls")
    for name, sec in rows:
        print(f"{name:<46} | {sec * 1e6:>10.1f} us")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--fused", default=None, metavar="RUN",
                    help="time a run's fused detector instead ('tiny': the slow test's run)")
    args = ap.parse_args()
    if args.fused == "tiny":
        import sys

        sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..",
                                        "tests"))
        from test_deploy_fused import VISUAL_RUN, quick_run

        with tempfile.TemporaryDirectory() as tmp:
            fused(quick_run(os.path.join(tmp, "tiny"), **VISUAL_RUN), args.repeats)
        return
    if args.fused:
        fused(args.fused, args.repeats)
        return
    rng = np.random.default_rng(0)
    det = gmm.fit_gmr_detector(*make_data(2000, rng), modalities={"force": [0, 1, 2],
                               "distance": [3]}, num_components=3, key=jax.random.key(0))
    with tempfile.TemporaryDirectory() as tmp:
        runtime = deploy.load(export.export_detector(det, os.path.join(tmp, "d.npz")))
        onnx_rt = deploy.load(export.export_detector(det, os.path.join(tmp, "d"), format="onnx"))
        rows = []
        for batch in (1, 1000):
            x_in, x_out = make_data(batch, rng)

            def jax_path():
                out = gmm.gmr_detect(det, x_in, x_out)
                jax.block_until_ready(out)
                return np.asarray(out.pred), np.asarray(out.conf)

            t_np = median_time(lambda: runtime.score(x_in, x_out), args.repeats)
            t_jax = median_time(jax_path, args.repeats)
            t_onnx = median_time(lambda: onnx_rt.score(x_in, x_out), args.repeats)
            rows.append((batch, t_np, t_jax, t_onnx))
    print(f"device: {jax.devices()[0].platform}, {os.cpu_count()} cores; median of "
          f"{args.repeats} calls")
    print(f"{'batch':>6} | {'numpy runtime':>14} | {'jax (jit)':>12} | {'onnxruntime':>12} | "
          f"{'jax/numpy':>9} | {'onnx/numpy':>10}")
    for batch, t_np, t_jax, t_onnx in rows:
        print(f"{batch:>6} | {t_np * 1e6:>11.1f} us | {t_jax * 1e6:>9.1f} us | "
              f"{t_onnx * 1e6:>9.1f} us | {t_jax / t_np:>9.2f} | {t_onnx / t_np:>10.2f}")
        if batch > 1:
            print(f"{'':>6} | per frame: numpy {t_np / batch * 1e6:.2f} us, jax "
                  f"{t_jax / batch * 1e6:.2f} us, onnx {t_onnx / batch * 1e6:.2f} us")


if __name__ == "__main__":
    main()
