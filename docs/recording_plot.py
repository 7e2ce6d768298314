"""Regenerates docs/img/recording_voraus.png and docs/foxglove_layout.json.

Run from the repository root (the voraus-AD extract lies in ``../shared/data/voraus/``)::

    JAX_PLATFORMS=cpu python docs/recording_plot.py [PARQUET]
"""

import json
import sys
from pathlib import Path

import jax
import numpy as np

from ivadjax import gmm as G
from ivadjax import io
from ivadjax.eval import plot_episode

ROOT = Path(__file__).resolve().parents[1]
PARQUET = Path(sys.argv[1]) if len(sys.argv) > 1 else \
    ROOT.parent / "shared" / "data" / "voraus" / "test.parquet"


def layout() -> dict:
    """A Foxglove layout: camera with annotations, 3D view, score, feature and log panels."""
    import foxglove.layouts as fl

    plot = lambda title, paths: fl.PlotPanel(config=fl.PlotConfig(  # noqa: E731
        paths=[fl.PlotSeries(value=p, label=p.split(".")[-1] if "expert" not in p
                             else p.split("/")[-1]) for p in paths]))
    scores = plot("scores", ["/ivadjax/expert/fused.conf", "/ivadjax/expert/gmr.conf",
                             "/ivadjax/expert/gmr.eps", "/ivadjax/annotation.label"])
    feats = plot("features", ["/ivadjax/features.force_z", "/ivadjax/features.dist_contact",
                              "/ivadjax/annotation.phase"])
    image = fl.ImagePanel(config=fl.ImageConfig(image_mode=fl.ImageModeConfig(
        image_topic="/camera/image", annotations={"/camera/annotations": {"visible": True}})))
    return json.loads(fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(content=image), fl.SplitItem(content=fl.LogPanel())])),
        fl.SplitItem(content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(content=scores), fl.SplitItem(content=feats)]))])).to_json())


def main():
    ep = io.load_voraus(PARQUET)
    pick = lambda idx: ep.replace(**{f: getattr(ep, f)[idx] for f in  # noqa: E731
                                     ("features", "phase", "skill", "label", "anomaly",
                                      "onset")})
    train = pick(np.array([1, 2]))  # normal samples of the training variant PRE_A
    model = G.fit_skill_gmr(train, inputs=[f"target_position_{i}" for i in (1, 2, 3)],
                            modalities={"current": [f"motor_iq_{i}" for i in (1, 2, 3)]},
                            num_components=1, key=jax.random.key(0), reg_covar=1e-3)
    out = G.skill_gmr_detect(model, ep)
    img = ROOT / "docs" / "img" / "recording_voraus.png"
    plot_episode(ep, 0, outputs={"gmr": out}, path=str(img),
                 features=[f"motor_iq_{i}" for i in (1, 2, 3)],
                 title="voraus-AD sample 12 (axis friction): motor currents, GMR expert")
    for b in range(ep.num_episodes):
        print(f"episode {b}: anomaly {ep.anomaly_names[int(ep.anomaly[b])]:14s} "
              f"flagged frames {float(np.asarray(out.pred[b]).mean()):.2f}  "
              f"max eps {float(np.asarray(out.eps[b]).max()):.2f}")
    try:
        (ROOT / "docs" / "foxglove_layout.json").write_text(json.dumps(layout(), indent=1)
                                                            + "\n")
    except (ImportError, AttributeError, TypeError) as err:
        print(f"layout not regenerated: {err}")
    print(f"wrote {img.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
