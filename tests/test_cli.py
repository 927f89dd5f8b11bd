"""The `usfnav` command line as a user meets it: help, info, preview, features and the main job."""

from __future__ import annotations

import json
import platform
import shutil

import h5py
import numpy as np
import pytest
import torch
from PIL import Image

from common.scenes.format import load_scene
from deploy.cli import main
from tests.service import usfnav

COMMANDS = [
    [],
    ["demo"],
    ["train"],
    ["pretrain"],
    ["learner"],
    ["actor"],
    ["relay"],
    ["launch"],
    ["eval"],
    ["eval", "zero-shot"],
    ["eval", "finetune"],
    ["report"],
    ["dashboard"],
    ["plot"],
    ["scenes"],
    ["scenes", "info"],
    ["scenes", "build"],
    ["scenes", "features"],
    ["scenes", "preview"],
    ["secure"],
    ["secure", "init"],
    ["secure", "add-actor"],
    ["secure", "add-relay"],
    ["secure", "revoke"],
]


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c) or "usfnav")
def test_every_command_explains_itself(command, capsys):
    # in this process: the other tests here run the installed command; 18 interpreters importing torch only
    # to print help would cost 40 s of CI
    with pytest.raises(SystemExit) as exited:
        main([*command, "--help"])
    help_text = capsys.readouterr().out
    assert exited.value.code == 0 and "usage: usfnav" in help_text
    assert len(help_text.splitlines()) > 4
    assert "(default: None)" not in " ".join(help_text.split())  # an option without a default says what happens


def test_info_summarises_a_generated_scene(tiny_path):
    result = usfnav("scenes", "info", str(tiny_path))
    assert result.returncode == 0, result.stderr
    scene = load_scene(tiny_path)
    out = result.stdout
    assert f"states            {scene.num_states}" in out
    assert "0, 90, 180, 270 degrees" in out
    assert f"extractor: {scene.feature_extractor}" in out
    assert "reachability      100.0%" in out
    assert "training goals    " + " ".join(map(str, scene.training_goals)) in out


def test_preview_writes_a_contact_sheet(tiny_path, tmp_path):
    out = tmp_path / "sheet.png"
    result = usfnav("scenes", "preview", str(tiny_path), "--out", str(out), "--count", "4", "--width", "100")
    assert result.returncode == 0, result.stderr
    assert Image.open(out).size == (400, 75)


def test_resnet50_without_weights_fails_clearly(tiny_path, tmp_path):
    result = usfnav("scenes", "features", str(tiny_path), "--extractor", "resnet50")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "--weights PATH" in result.stderr
    missing = usfnav(
        "scenes", "features", str(tiny_path), "--extractor", "resnet50", "--weights", str(tmp_path / "none.pth")
    )
    assert missing.returncode == 2 and "does not exist" in missing.stderr
    fake = tmp_path / "resnet50.pth"
    fake.write_bytes(b"not weights")
    broken = usfnav("scenes", "features", str(tiny_path), "--extractor", "resnet50", "--weights", str(fake))
    assert broken.returncode == 2 and "Traceback" not in broken.stderr
    assert "torchvision" in broken.stderr or "state dict" in broken.stderr


def test_features_command_rewrites_and_names_the_extractor(tiny_path, tmp_path):
    copy = tmp_path / "copy.h5"
    shutil.copy(tiny_path, copy)
    with h5py.File(copy, "r+") as f:
        del f["resnet_feature"]
        f.create_dataset("resnet_feature", data=np.zeros((f["graph"].shape[0], 2048), np.float32))
        f.attrs["feature_extractor"] = "zeros"
    result = usfnav("scenes", "features", str(copy))
    assert result.returncode == 0, result.stderr
    rewritten, original = load_scene(copy), load_scene(tiny_path)
    assert rewritten.feature_extractor == original.feature_extractor
    np.testing.assert_allclose(rewritten.features, original.features)


def test_main_job_trains_with_a_local_learner_and_actors(tmp_path):
    result = usfnav("demo", "--out", str(tmp_path), "--frames", "20000", expected=40)  # builds the scene, then trains
    assert result.returncode == 0, result.stderr
    assert "tiny_living_room" in result.stdout and "learner: actor actor-1 joined" in result.stdout
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["updates"] > 0 and set(summary["actors"]) == {"actor-0", "actor-1"}
    assert "policy lag min/mean/max" in result.stdout and f"checkpoint {summary['checkpoint']}" in result.stdout
    assert (
        tmp_path / "run" / "dashboard.rrd"
    ).stat().st_size > 0 and f"usfnav dashboard {tmp_path / 'run'}" in result.stdout
    run = tmp_path / "run"
    assert {"config.toml", "checkpoint.pt", "console.log", "summary.json", "dashboard.json"} <= {
        p.name for p in run.iterdir()
    }
    # where the run came from, and why it stopped
    assert summary["stopped"] in ("frames", "target") and summary["seed"] == 0
    made = summary["provenance"]
    assert made["libraries"]["torch"] == torch.__version__ and made["python"] == platform.python_version()
    assert {"usfnav", "git", "host", "cpu", "cpu_bf16_units", "started", "ended", "argv"} <= set(made)
    assert made["device"] == "cpu" or torch.cuda.is_available()
    assert made["precision"] in ("bf16", "fp32") and made["started"] <= made["ended"]
    scene = load_scene(next((tmp_path / "scenes").glob("*.h5")))
    assert made["scenes"] == [{"name": scene.name, "content_hash": scene.content_hash, "states": scene.num_states}]
    assert torch.load(run / "checkpoint.pt", weights_only=True)["provenance"]["scenes"] == made["scenes"]
    console = (run / "console.log").read_text()
    assert "learner: actor actor-1 joined" in console and f"checkpoint {summary['checkpoint']}" in console
    ended = json.loads((run / "dashboard.json").read_text())
    assert ended["ended"] >= made["started"] and ended["url"] is None and ended["pid"] is None


def test_bad_input_gets_a_message_not_a_traceback(tmp_path):
    result = usfnav("scenes", "build", "--preset", "tiny", "--out", str(tmp_path), "--size", "big")
    assert result.returncode == 2 and "HEIGHTxWIDTH" in result.stderr
    empty = usfnav("scenes", "info", str(tmp_path))
    assert empty.returncode == 1 and "at least one *.h5 scene" in empty.stderr
