"""Build records tell finished from begun: a rebuild cut short (file too large, Ctrl-C) leaves a
record that makes the next run finish it, and every file kept is one that a build with the
asked options wrote (its build id, size and SHA-256 as recorded when it landed)."""
import errno
import json

import numpy as np
import pytest

from minkunext.data import submaps as submaps_mod
from minkunext.data.checksums import file_digest
from minkunext.data.frame import SubmapFrame
from minkunext.data.prepare import prepare_run
from minkunext.data.submaps import SubmapOptions, build_finished, record_path

from test_preprocess import street_scan

SCANS = 24


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """A folder of 24 metric scans 1 m apart along x and their pose CSV."""
    d = tmp_path_factory.mktemp("scans")
    rng = np.random.default_rng(0)
    base = street_scan(rng, 6000)
    (d / "scans").mkdir()
    for i in range(SCANS):
        (base - [i, 0, 0] + rng.normal(0, 0.01, base.shape)).astype(np.float32).tofile(
            d / "scans" / f"{i:06d}.bin")
    rows = [f"{i * 0.1:.1f},{float(i)},0.0" for i in range(SCANS)]
    (d / "poses.csv").write_text("timestamp,x,y\n" + "\n".join(rows) + "\n")
    return d


def _opts(length=6.0, crop=25.0):
    return SubmapOptions(length=length, spacing=3.0,
                         frame=SubmapFrame(num_points=256, crop=crop, scale=25.0))


def _prepare(scans, out, opts, **kw):
    return prepare_run(scans / "scans", scans / "poses.csv", out, "r", options=opts,
                       progress=False, **kw)


def _files(out):
    folder = out / "r" / "pointcloud_20m"
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.bin"))}


def _too_large_after(k):
    """A writer that fails like ``ulimit -f`` after k submaps."""
    real = submaps_mod.write_submap
    done = []

    def write(path, pts):
        if len(done) >= k:
            raise OSError(errno.EFBIG, "File too large")
        done.append(path)
        real(path, pts)
    return write, OSError


def _interrupted_after(k):
    """A writer that sees Ctrl-C after k submaps."""
    real = submaps_mod.write_submap
    done = []

    def write(path, pts):
        if len(done) >= k:
            raise KeyboardInterrupt
        done.append(path)
        real(path, pts)
    return write, KeyboardInterrupt


FAULTS = {"file_too_large": _too_large_after, "ctrl_c": _interrupted_after}
CHANGES = {"length": ({"length": 6.0}, {"length": 8.0}),  # bad case 3 of issue 24
           "crop": ({"crop": 25.0}, {"crop": 20.0})}  # bad case 4


@pytest.mark.parametrize("fault", sorted(FAULTS))
@pytest.mark.parametrize("change", sorted(CHANGES))
def test_an_interrupted_rebuild_is_finished_by_the_next_run(scans, tmp_path, monkeypatch,
                                                            fault, change):
    old, new = (_opts(**kw) for kw in CHANGES[change])
    out, ref = tmp_path / "A", tmp_path / "fresh"
    _prepare(scans, out, old)
    before = _files(out)
    assert len(before) >= 5
    writer, raised = FAULTS[fault](2)
    monkeypatch.setattr(submaps_mod, "write_submap", writer)
    with pytest.raises(raised):
        _prepare(scans, out, new, rebuild=True)
    monkeypatch.undo()
    rec = json.loads(record_path(out / "r", "pointcloud_20m").read_text())
    assert rec["state"] == "building" and not build_finished(out / "r", "pointcloud_20m")
    # a run with the options of the unfinished rebuild, without rebuild: finishes it
    r = _prepare(scans, out, new)
    _prepare(scans, ref, new)  # what a clean build with these options writes
    assert _files(out) == _files(ref)  # every file rebuilt with the new options, no old one left
    assert (out / "r" / "pointcloud_locations_20m.csv").read_bytes() == (
        ref / "r" / "pointcloud_locations_20m.csv").read_bytes()
    assert build_finished(out / "r", "pointcloud_20m") and len(r["locations"]) == len(_files(ref))
    sums = json.loads((out / "r" / "pointcloud_20m.sha256.json").read_text())["files"]
    for name, data in _files(out).items():
        assert sums[name][:2] == file_digest(out / "r" / "pointcloud_20m" / name)
    assert len({v[2] for v in sums.values()}) == 1  # one build id: the new options'


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_an_interrupted_rebuild_is_not_abandoned_for_the_old_options(scans, tmp_path,
                                                                     monkeypatch, fault):
    """Back to the old options without rebuild: refused (the folder holds both kinds)."""
    old, new = _opts(length=6.0), _opts(length=8.0)
    out = tmp_path / "A"
    _prepare(scans, out, old)
    writer, raised = FAULTS[fault](1)
    monkeypatch.setattr(submaps_mod, "write_submap", writer)
    with pytest.raises(raised):
        _prepare(scans, out, new, rebuild=True)
    monkeypatch.undo()
    with pytest.raises(ValueError, match=r"unfinished build \(options.length: 8.0 -> 6.0\)"):
        _prepare(scans, out, old)


def test_a_file_of_the_same_name_from_other_options_is_rebuilt(scans, tmp_path):
    """Bytes that match the old checksums do not vouch for the new options."""
    old, new = _opts(crop=25.0), _opts(crop=20.0)
    out, ref = tmp_path / "A", tmp_path / "fresh"
    _prepare(scans, out, old)
    _prepare(scans, ref, new)
    # the record says 'done with the new options' but one file is still of the old build
    folder = out / "r" / "pointcloud_20m"
    name = sorted(_files(out))[1]
    keep = (folder / name).read_bytes()
    _prepare(scans, out, new, rebuild=True)
    (folder / name).write_bytes(keep)  # a stale copy put back
    r = _prepare(scans, out, new)
    assert _files(out) == _files(ref) and r["changed"] == 1


def test_a_fresh_build_cut_short_resumes_keeping_only_what_it_wrote(scans, tmp_path,
                                                                    monkeypatch):
    out, ref = tmp_path / "A", tmp_path / "fresh"
    writer, _ = _interrupted_after(3)
    monkeypatch.setattr(submaps_mod, "write_submap", writer)
    with pytest.raises(KeyboardInterrupt):
        _prepare(scans, out, _opts())
    monkeypatch.undo()
    assert not build_finished(out / "r", "pointcloud_20m")
    assert not (out / "r" / "pointcloud_locations_20m.csv").exists()
    calls = []
    real = submaps_mod.write_submap
    monkeypatch.setattr(submaps_mod, "write_submap", lambda p, x: calls.append(p) or real(p, x))
    _prepare(scans, out, _opts())
    monkeypatch.undo()
    _prepare(scans, ref, _opts())
    assert _files(out) == _files(ref) and len(calls) == len(_files(ref)) - 3


def test_a_half_rebuilt_run_is_not_read_as_finished(scans, tmp_path, monkeypatch):
    """During a rebuild the old location CSV is gone (written again at the end), and a map is
    not built from an unfinished run."""
    from minkunext.mapping.build import read_run_folder
    out = tmp_path / "A"
    _prepare(scans, out, _opts(length=6.0))
    csv = out / "r" / "pointcloud_locations_20m.csv"
    assert csv.is_file()
    writer, _ = _interrupted_after(1)
    monkeypatch.setattr(submaps_mod, "write_submap", writer)
    with pytest.raises(KeyboardInterrupt):
        _prepare(scans, out, _opts(length=8.0), rebuild=True)
    monkeypatch.undo()
    assert not csv.exists()
    csv.write_text("timestamp,northing,easting\n1,0,0\n")  # a CSV put back by hand
    with pytest.raises(ValueError, match=r"unfinished build \(interrupted\); run the same "
                                         r"prepare again"):
        read_run_folder(out / "r", "pointcloud_20m", "pointcloud_locations_20m.csv")


def test_synth_refuses_another_town_and_finishes_an_interrupted_rebuild(tmp_path, monkeypatch):
    from minkunext.data.synth.generate import generate_town

    def files(root):
        return {p.relative_to(root).as_posix(): p.read_bytes()
                for p in sorted((root / "synth").rglob("*.bin"))}
    town = dict(progress=False, runs=1)
    generate_town(tmp_path / "T", "tiny", **town)
    with pytest.raises(ValueError, match=r"holds a town of another configuration \(seed: 0 -> 1\)"
                                         r"; rebuild it \(rebuild=True, synth --rebuild\)"):
        generate_town(tmp_path / "T", "tiny", seed=1, **town)
    writer, _ = _interrupted_after(3)
    monkeypatch.setattr(submaps_mod, "write_submap", writer)
    with pytest.raises(KeyboardInterrupt):
        generate_town(tmp_path / "T", "tiny", change=0.5, rebuild=True, **town)
    monkeypatch.undo()
    cfg = json.loads((tmp_path / "T" / "synth" / "synth_config.json").read_text())
    assert cfg["state"] == "building" and cfg["change"] == 0.5
    generate_town(tmp_path / "T", "tiny", change=0.5, **town)  # same as the rebuild: finishes it
    generate_town(tmp_path / "fresh", "tiny", change=0.5, **town)
    assert files(tmp_path / "T") == files(tmp_path / "fresh")
    assert json.loads((tmp_path / "T" / "synth" / "synth_config.json").read_text())["state"] == \
        "done"


def test_synth_frame_scale_is_recorded_checked_and_old_records_read_as_max(tmp_path, monkeypatch):
    from dataclasses import replace

    import numpy as np

    from minkunext.data.synth import generate as gen
    from minkunext.data.synth.presets import PRESETS
    with pytest.raises(ValueError, match="scale: expected one of"):
        gen.generate_town(tmp_path / "bad", "tiny", progress=False, runs=1, frame_scale="median")
    assert not (tmp_path / "bad").exists()  # refused before anything is written
    seen = []
    monkeypatch.setattr(gen, "scan", lambda *a, **k: np.zeros((1, 3), np.float32))
    monkeypatch.setattr(gen, "build_submaps", lambda *a, options, **k: seen.append(options) or [])
    gen.generate_town(tmp_path / "T", "tiny", progress=False, runs=1, frame_scale="crop")
    assert {o.frame.scale for o in seen} == {"crop"} and len(seen) == 2  # test and training
    # a record written before frame_scale existed is a town of the released "max" rule
    base = tmp_path / "old" / "synth"
    cfg = replace(PRESETS["tiny"], runs=1)
    gen._begin_town(base, cfg, rebuild=False)
    rec = json.loads((base / "synth_config.json").read_text())
    del rec["frame_scale"]
    (base / "synth_config.json").write_text(json.dumps(rec))
    gen._begin_town(base, cfg, rebuild=False)  # the same town: resumes
    (base / "synth_config.json").write_text(json.dumps(rec))  # old again (begin rewrote it)
    with pytest.raises(ValueError, match=r"another configuration \(frame_scale: 'max' -> 'crop'\)"):
        gen._begin_town(base, replace(cfg, frame_scale="crop"), rebuild=False)


@pytest.mark.parametrize("argv, expected", [
    ([], {}),
    (["--scale", "crop"], {"frame_scale": "crop"}),
    (["--scale", "30"], {"frame_scale": 30.0}),
    (["--train-spacing", "7.5", "--runs", "2"], {"train_spacing": 7.5, "runs": 2}),
    (["--workers", "3"], {"workers": 3}),
])
def test_synth_cli_passes_the_frame_and_spacing_to_the_generator(tmp_path, monkeypatch, argv,
                                                                  expected):
    from minkunext.cli import main
    from types import SimpleNamespace

    from minkunext.data.synth import generate as gen
    seen = {}

    def fake(out, preset, **kw):
        seen.update(kw)
        return {"scans": 0, "rays": 0, "sim_s": 0.0, "scans_per_s": 0.0, "rays_per_s": 0.0,
                "prep_s": 0.0, "test_submaps": 0, "train_submaps": 0,
                "area": SimpleNamespace(folder="synth")}

    monkeypatch.setattr(gen, "generate_town", fake)
    assert main(["synth", "--out", str(tmp_path / "T"), "--preset", "tiny", *argv]) == 0
    expected = {"workers": None, **expected}  # the CLI's default: one a CPU
    assert {k: v for k, v in seen.items() if k not in ("seed", "rebuild")} == expected


def test_synth_cli_refuses_an_unknown_scale_naming_it(tmp_path, capsys):
    from minkunext.cli import main
    assert main(["synth", "--out", str(tmp_path / "T"), "--preset", "tiny", "--scale", "wide"]) == 2
    assert "--scale" in capsys.readouterr().err
    assert not (tmp_path / "T").exists()
