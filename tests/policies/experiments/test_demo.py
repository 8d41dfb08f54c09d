"""The demo pipeline end to end, at a test scale."""

from __future__ import annotations

import json
from pathlib import Path

from lobby_sim.viz.rerun_logger import recorded_entities, recorded_views
from policies.experiments.demo import run_demo


def test_demo_pipeline_writes_report_and_recording(tmp_path):
    report = run_demo(tmp_path / "demo", scale="micro", progress=False)
    text = report.read_text()
    assert "Table I" in text and "| TFVT-HRI | trigger_only |" in text
    table = (tmp_path / "demo" / "table1" / "table1.md").read_text()
    for row in ("| w/o self-memory | trigger_only |", "| paper's setting | trigger_only |",
                "A event P / R / F1 (busy)"):
        assert row in table, row
    assert "| reactive (wake word) |" in text and "rerun " in text
    # The report explains itself: what is compared, what the figures mean, the paper beside.
    for part in ("## What is compared", "## What the figures mean", "**AP**", "**AR**",
                 "**Success rate**", "**Latency**", "| paper (ICRA 2021) |",
                 "| trained by this demo |", "| TFVT (trained by this demo) |"):
        assert part in text, part
    # The shipped model acts in the study and the recording.
    assert "| TFVT (pretrained) |" in text and "| pretrained (shipped) |" in text
    assert json.loads((tmp_path / "demo" / "demo.manifest.json").read_text())["policy"] == \
        "pretrained"
    assert "nan" not in text.split("## Simulated user study")[1]
    rrd = tmp_path / "demo" / "demo.rrd"
    assert rrd.is_file()
    entities = recorded_entities(rrd)
    assert "/world/pedestrians" in entities and "/model/trigger_prob" in entities
    # The README's picture (`make picture`) is made the same way: at least the same size.
    import matplotlib.image as mpimg

    from policies.experiments.demo import PICTURE

    picture = mpimg.imread(tmp_path / "demo" / "lobby.png")
    assert picture.shape[:2] == (PICTURE["size"][1], PICTURE["size"][0])
    docs = Path(__file__).resolve().parents[3] / "docs" / "lobby.png"
    assert mpimg.imread(docs).shape == picture.shape
    assert {v["origin"] for v in recorded_views(rrd)} >= {"/world", "/camera", "/model"}
    assert (tmp_path / "demo" / "online" / "online.png").is_file()
    # What made every output: the demo's own manifest, and those of its parts.
    manifest = json.loads((tmp_path / "demo" / "manifest.json").read_text())
    assert manifest["kind"] == "demo" and manifest["scale"] == "micro"
    assert manifest["lobby_sim_version"] and manifest["torch_version"]
    assert manifest["online"]["seeds"] and manifest["recording"]["seed"] == 90_000
    assert {"report.md", "demo.rrd", "table1", "online"} <= set(manifest["outputs"])
    for part in ("online/manifest.json", "demo.manifest.json", "table1/manifest.json"):
        assert (tmp_path / "demo" / part).is_file(), part
