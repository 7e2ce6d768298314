"""Latency of the fused detector per frame at batch 1, as it runs online.

One frame is: the GMR expert of the current skill on the proprioceptive features,
the visual k-NN expert (MobileNetV2 features at 224x224 from the camera frame, then
the single-frame two-stage search against a memory bank), the stage classifier (its CNN on the 64x64 frame), and the causal gate's online step
(over the last ``receptive_field`` frames of expert scores). Each piece is jitted once
and timed separately (median of many calls, after warm-up); ``gate_predict`` on the same
window is timed too (it checks its inputs on the host, a device synchronisation per
call). The fused figure is the library's one jitted function per frame,
``ivadjax.export.make_frame_step`` (GMR + k-NN search given the backbone features +
stage classifier + gate + majority filter, the function the fused ONNX graph is made
of), at a camera frame and between camera frames, plus the backbone.

The memory bank holds unit random vectors of the real shape (``--bank-images``
frames x 196 patches x 512 channels, as MobileNetV2 gives); the search cost depends
on the sizes only. The GMR and gate parameters are fitted on small synthetic data.

    python benchmarks/fused.py                  # CPU or GPU, whichever jax uses
    python benchmarks/fused.py --bank-images 2000
"""

from __future__ import annotations

import argparse
import statistics

import jax
import jax.numpy as jnp
import numpy as np

from _timing import timed  # benchmarks/_timing.py


def median_ms(fn, repeats: int) -> float:
    return 1e3 * statistics.median(timed(fn, repeats, warmup=5)[0])


def main(argv=None):
    from ivadjax import gmm, knn, models, moe
    from ivadjax.gmm._skills import _skill_detect_modalities

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bank-images", type=int, default=1104, help="frames in the bank "
                   "(default: 24 demonstrations x 46 frames)")
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--weights", default="imagenet", help="'imagenet' or 'none'")
    args = p.parse_args(argv)
    dev = jax.devices()[0]
    print(f"fused detector latency per frame, batch 1; jax {jax.__version__} on "
          f"{dev.platform} ({dev.device_kind})", flush=True)
    rng = np.random.default_rng(0)

    # GMR expert: 4 skills, 4 pose inputs, force (3) + distance (1) outputs.
    x = rng.normal(size=(4 * 300, 8)).astype(np.float32)
    skill = np.repeat(np.arange(4), 300)
    weights = np.stack([(skill == s) for s in range(4)]).astype(np.float32)
    dets = jax.vmap(lambda w, k: gmm.fit_gmr_detector(
        x[:, :4], x[:, 4:], modalities={"force": [0, 1, 2], "distance": [3]},
        num_components=2, key=k, weights=w))(jnp.asarray(weights),
                                             jax.random.split(jax.random.key(0), 4))
    model = gmm.SkillGMR(detectors=dets, input_index=(0, 1, 2, 3), output_index=(4, 5, 6, 7),
                         skill_names=("a", "b", "c", "d"), feature_names=tuple("abcdefgh"))
    frame_feat = jnp.asarray(x[:1])
    one_skill = jnp.zeros((1,), jnp.int32)
    # per-modality scores [force, distance] of the frame, as the gate reads them
    gmr_call = lambda: _skill_detect_modalities(  # noqa: E731
        model, frame_feat[:, :4], frame_feat[:, 4:], one_skill).eps[:, 0]

    # Visual k-NN expert.
    weights_arg = None if args.weights == "none" else args.weights
    bb = models.get_backbone("mobilenet_v2", weights=weights_arg, input_size=224)
    image = jnp.asarray(rng.integers(0, 256, (1, 64, 64, 3), dtype=np.uint8))
    patches, glob = bb.extract(image)
    p_dim, g_dim = patches.shape[-1], glob.shape[-1]
    n_patch = patches.shape[1] * patches.shape[2]
    unit = lambda a: a / np.linalg.norm(a, axis=-1, keepdims=True)  # noqa: E731
    bank = knn.build_bank(
        unit(rng.normal(size=(args.bank_images, n_patch, p_dim)).astype(np.float32)),
        unit(rng.normal(size=(args.bank_images, g_dim)).astype(np.float32)))
    scorer = knn.make_stream_scorer(bank, k=10, top_images=10, refine=3)
    extract = lambda: bb.extract(image)  # noqa: E731

    def knn_call():
        pt, g = bb.extract(image)
        return scorer(pt.reshape(n_patch, p_dim), g[0])[1]

    # Gate over 4 experts, on its receptive field of past frames.
    b, t, e = 16, 60, 4
    eps = rng.uniform(0, 2, (b, t, e)).astype(np.float32)
    label = eps.max(-1) > 1.5
    gate, _ = moe.train_gate(eps, label, np.zeros((b, t), np.float32), np.zeros((b, t), np.int32),
                             key=jax.random.key(1), expert_names=("f", "d", "v", "s"),
                             num_skills=4, epochs=2)
    rf = gate.net.receptive_field
    window = jnp.asarray(eps[:1, :rf])
    ph, sk = jnp.zeros((1, rf)), jnp.zeros((1, rf), jnp.int32)
    batch_gate_call = lambda: moe.gate_predict(gate, window, ph, sk).prob[0, -1]  # noqa: E731
    state = moe.gate_stream_init(gate)
    for t in range(rf):
        state, _, _ = moe.gate_stream_step(gate, state, eps[0, t], 0.0, 0)
    zero_phase, zero_skill = jnp.zeros(()), jnp.zeros((), jnp.int32)

    def gate_call(e_t=jnp.asarray(eps[0, 0])):
        return moe.gate_stream_step(gate, state, e_t, zero_phase, zero_skill)[1]

    # The one jitted function per frame, from a fused payload of these parts.
    from ivadjax.export import FrameInput, frame_params, make_frame_step
    from ivadjax.export._fused import fused_payload
    from ivadjax.pipeline import Context, Run

    names = ("gmr_force", "gmr_distance", "visual_knn", "stage_classifier")
    net = moe.CausalGateNet(num_experts=4, hidden=gate.hidden, kernel=gate.kernel,
                            layers=gate.layers)
    fgate = moe.Gate(params={"net": gate.params["net"], "log_scale": jnp.zeros((4, 8)),
                             "log_alpha": jnp.zeros((3,))}, expert_names=names, num_skills=4,
                     hidden=net.hidden, kernel=net.kernel, layers=net.layers,
                     num_groups=(8, 8, 1, 1), alpha_index=(0, 0, 1, 2))
    stage = moe.StageExpert(model=moe.stage_classifier_init(jax.random.key(4), 4), image_size=64)
    vis = moe.VisualKNN(bank=bank, threshold=jnp.float32(0.2), alpha=jnp.float32(2.0))
    run = Run(path="", manifest={"task": "bench", "window": 5,
                                 "experts": ["gmr", "visual_knn", "stage_classifier"]},
              experts={"gmr": model, "visual_knn": vis, "stage_classifier": stage}, gate=fgate,
              context=Context(task="bench", features={}, backbone=bb), handset=None)
    manifest, fparams, arrays, _ = fused_payload(run, require_onnx=False)
    fs = make_frame_step(manifest, arrays)
    fstep = jax.jit(fs.step)
    fp = jax.tree.map(jnp.asarray, frame_params(manifest, fparams))
    fstate = fs.init()
    pt, gg = bb.extract(image)
    frame = FrameInput(features=jnp.asarray(x[0]), skill=jnp.int32(1), phase=jnp.float32(0.4),
                       has_image=jnp.asarray(True), patches=pt.reshape(n_patch, p_dim),
                       global_features=gg[0], image=image[0].astype(jnp.float32) / 255.0)
    no_image = frame._replace(has_image=jnp.asarray(False))
    frame_call = lambda fr: fstep(fstate, fp, fr)[1].prob  # noqa: E731
    stage_jit = jax.jit(lambda im, sk: moe.stage_classifier_apply(stage.model, im, sk))
    image01 = image.astype(jnp.float32) / 255.0

    def fused():
        pt, gg = bb.extract(image)
        return frame_call(frame._replace(patches=pt.reshape(n_patch, p_dim),
                                         global_features=gg[0]))

    rows = [("GMR expert (per-skill, 1 frame)", median_ms(gmr_call, args.repeats)),
            ("MobileNetV2 features, 224x224", median_ms(extract, args.repeats)),
            (f"k-NN expert (features + two-stage, bank {args.bank_images} frames = "
             f"{args.bank_images * n_patch:,} patches)", median_ms(knn_call, args.repeats)),
            (f"gate online step ({rf}-frame causal window)", median_ms(gate_call, args.repeats)),
            ("gate_predict on the same window (host-checked)",
             median_ms(batch_gate_call, args.repeats)),
            ("stage classifier CNN, 64x64 frame", median_ms(lambda: stage_jit(image01, one_skill),
                                                           args.repeats)),
            ("one jitted frame function, frame without image",
             median_ms(lambda: frame_call(no_image), args.repeats)),
            ("one jitted frame function, camera frame (k-NN + stage + GMR + gate)",
             median_ms(lambda: frame_call(frame), args.repeats)),
            ("fused: backbone + one jitted frame function, camera frame",
             median_ms(fused, args.repeats))]
    width = max(len(r[0]) for r in rows)
    print(f"{'stage':<{width}}  median ms")
    for name, ms in rows:
        print(f"{name:<{width}}  {ms:9.2f}")
    return rows


if __name__ == "__main__":
    main()
