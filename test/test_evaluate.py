"""sc3k-eval end to end on real KeypointNet test clouds with the shipped checkpoint."""
import json
import subprocess
import sys

from conftest import KEYPOINTNET, ROOT


def test_eval_command_writes_numbers_tables_and_pictures(tmp_path):
    out = tmp_path / "eval"
    code = "import sys; from sc3k_core.cli import eval_main; sys.exit(eval_main(sys.argv[1:]))"
    proc = subprocess.run([sys.executable, "-c", code, "--data", str(KEYPOINTNET), "--split",
                           "test", "--rotations", "2", "--sweeps", "noise,partial,dense", "--out",
                           str(out), "--pictures", "2", "--quiet"],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "| so3 |" in proc.stdout and "| upright |" in proc.stdout
    report = json.loads((out / "results.json").read_text())
    res = report["results"]
    assert report["dataset"]["objects"] == 8
    assert {"canonical", "upright", "so3", "so3_noise_0.06", "so3_partial"} <= set(res)
    # dense sweep: every sampler on 50k-point resamplings still puts keypoints on the object
    for method in ("fps", "random_fps", "voxel_fps", "random"):
        assert res[f"so3_dense_{method}"]["inclusivity_0.1"] > 80
    for name in ("upright", "so3"):
        r = res[name]
        for key in ("inclusivity_0.05", "inclusivity_0.1", "coverage", "das_das", "das_forward",
                    "das_backward", "me_mean", "me_std", "pose_err_mean_deg",
                    "pose_err_median_deg"):
            assert key in r and r[key] == r[key]  # present and not NaN
        assert 0 <= r["inclusivity_0.1"] <= 100 and 0 <= r["das_das"] <= 100
    for png in ("keypoints.png", "robustness_noise.png"):
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_eval_rejects_bad_arguments_in_one_line(tmp_path):
    code = "import sys; from sc3k_core.cli import eval_main; sys.exit(eval_main(sys.argv[1:]))"
    for args, msg in ((["--rotations", "1"], "--rotations"), (["--sweeps", "magic"], "sweep"),
                      (["--data", str(tmp_path), "--category", "bathtub"], "annotation")):
        proc = subprocess.run([sys.executable, "-c", code, "--data", str(KEYPOINTNET)] + args,
                              cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 2 and msg in proc.stderr and "Traceback" not in proc.stderr
