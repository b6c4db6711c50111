"""The face workflow: checked inputs, regions merged into tiled maps, the report, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from microgeo import cli
from services import exr_tiles, imageio
from services.errors import InvalidInput
from services.mesostructure import generate_face_mesostructure
from services.skin import generate_skin
from services.synthesis import face

B_PITCH, EX_PITCH = 60.0, 7.0


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("face")
    disp, _ = generate_face_mesostructure((64, 64), pixel_size_um=B_PITCH, seed=1)
    meso = imageio.write_exr(
        d / "meso.exr", disp, kind="displacement", pixel_size_um=B_PITCH, units="um"
    )
    mask = np.zeros((64, 64), np.uint8)
    mask[6:28, 8:56] = 1  # forehead
    mask[36:60, 6:30] = 4  # a cheek
    mask[30:34, 40:50] = 6  # an upper eyelid: from the forehead exemplar
    mask_png = imageio.write_mask_png(d / "mask.png", mask)
    ex = generate_skin((320, 448), region="forehead", pixel_size_um=EX_PITCH, seed=2)
    exdir = d / "ex_forehead"
    imageio.write_exr(
        exdir / "displacement.exr", ex, kind="displacement", pixel_size_um=EX_PITCH, units="um"
    )
    spec = (0.06 + 0.01 * np.tanh(ex / ex.std())).astype(np.float32)
    imageio.write_exr(
        exdir / "specular_albedo.exr", spec, kind="specular_albedo", pixel_size_um=EX_PITCH
    )
    cheek = generate_skin((320, 448), region="cheek", pixel_size_um=EX_PITCH, seed=3)
    cheek_exr = imageio.write_exr(
        d / "cheek.exr", cheek, kind="displacement", pixel_size_um=EX_PITCH
    )
    tiny = imageio.write_exr(
        d / "tiny.exr", cheek[:40, :40], kind="displacement", pixel_size_um=EX_PITCH
    )
    small = imageio.write_exr(
        d / "small.exr", cheek[:160, :160], kind="displacement", pixel_size_um=EX_PITCH
    )
    return {
        "small": small,
        "dir": d,
        "meso": meso,
        "mask": mask_png,
        "mask_array": mask,
        "disp": disp,
        "exemplars": {"forehead": exdir, "cheeks": cheek_exr},
        "tiny": tiny,
    }


@pytest.fixture(scope="module")
def result(inputs):
    out = inputs["dir"] / "out"
    rep = face.synthesize_face(
        inputs["meso"], inputs["mask"], inputs["exemplars"], out_dir=out, tile=128
    )
    return out, rep


def test_face_writes_every_map_with_metadata(result):
    out, _rep = result
    for name, kind, nch in [
        ("displacement", "displacement", 1),
        ("normals", "normal", 3),
        ("specular_albedo", "specular_albedo", 1),
        ("source_map", "source_map", 2),
    ]:
        info = exr_tiles.image_info(out / f"{name}.exr")
        assert (info["width"], info["height"], info["nchannels"]) == (256, 256, nch), name
        assert info["kind"] == kind and info["pixel_size_um"] == B_PITCH / 4 and info["tiled"]
    assert (out / "previews" / "displacement.png").exists()
    saved = json.loads((out / "report.json").read_text())
    assert saved["out_shape"] == [256, 256] and saved["exemplars"].keys() == {"forehead", "cheeks"}
    assert not list(out.parent.glob(".out.*"))  # the temporary folder was renamed


def test_face_keeps_scan_outside_and_meso_inside(result, inputs):
    out, rep = result
    d = exr_tiles.read_region(out / "displacement.exr", 0, 256, 0, 256)
    src = exr_tiles.read_region(out / "source_map.exr", 0, 256, 0, 256)
    n = exr_tiles.read_region(out / "normals.exr", 0, 256, 0, 256)
    assert np.all(np.isfinite(d))
    np.testing.assert_allclose(np.linalg.norm(n, axis=2), 1.0, atol=1e-5)
    assert np.all(n[..., 2] > 0)
    # Far outside the regions: the scan upsampled, no exemplar source.
    assert np.all(src[0:8, 0:8] == -1)
    from services.resampling import resample

    up = resample(
        inputs["disp"], src_pitch=B_PITCH, dst_pitch=B_PITCH / 4, dst_box=(0, 256, 0, 256)
    )
    np.testing.assert_allclose(d[0:8, 0:8], up[0:8, 0:8], atol=1e-3)
    # Inside the forehead the source map points into the exemplar.
    inner = src[60:90, 100:160]
    assert inner.min() >= 0 and inner[..., 0].max() < 448 and inner[..., 1].max() < 320
    fh = rep["regions"]["forehead"]
    assert fh["mesostructure"]["corr"] >= 0.99
    assert 0.5 < fh["microstructure"]["hp_std_ratio"] < 2.0


def test_face_upper_eyelid_falls_back_on_the_forehead_exemplar(result, inputs):
    fi = face.validate_inputs(inputs["meso"], inputs["mask"], inputs["exemplars"])
    assert fi.labels == {1: "forehead", 4: "cheeks", 6: "forehead"}


def _expect(exc_match, **over):
    def run(inputs):
        args = {
            "meso": inputs["meso"],
            "mask": inputs["mask"],
            "exemplars": dict(inputs["exemplars"]),
        }
        for k, v in over.items():
            args[k] = v(inputs) if callable(v) else v
        with pytest.raises(InvalidInput, match=exc_match):
            face.validate_inputs(args.pop("meso"), args.pop("mask"), args.pop("exemplars"), **args)

    return run


@pytest.mark.parametrize(
    "case",
    [
        _expect(
            "smaller than twice its 5x5 window; give a larger exemplar",
            exemplars=lambda i: {"forehead": i["exemplars"]["forehead"], "cheeks": i["tiny"]},
        ),
        _expect(  # 160^2 at 7 um is 9^2 at the coarsest 120 um: three levels fit it
            r"is 9x9 px at 120 um/px: smaller than twice its 5x5 window; at most 3 pyramid "
            r"levels fit it \(levels=3\)",
            exemplars=lambda i: {"forehead": i["exemplars"]["forehead"], "cheeks": i["small"]},
        ),
        _expect("mask is 32x32", mask=lambda i: i["mask_array"][:32, :32]),
        _expect(
            "NaN",
            meso=lambda i: np.where(np.arange(64)[:, None] == 3, np.nan, i["disp"]),
            meso_pitch_um=B_PITCH,
        ),
        _expect("pitch is missing", meso=lambda i: i["disp"]),
        _expect("implausible scan pitch", meso=lambda i: i["disp"], meso_pitch_um=1e6),
        _expect(
            "unknown region 'elbow'",
            exemplars=lambda i: {**i["exemplars"], "elbow": i["exemplars"]["forehead"]},
        ),
        _expect(
            r"region 4 \(cheeks\) but no exemplar",
            exemplars=lambda i: {"forehead": i["exemplars"]["forehead"]},
        ),
        _expect(
            "unknown labels", mask=lambda i: np.where(i["mask_array"] == 4, 9, i["mask_array"])
        ),
        _expect(
            "no such file", exemplars=lambda i: {**i["exemplars"], "cheeks": i["dir"] / "none.exr"}
        ),
    ],
)
def test_validate_inputs_refuses_bad_inputs_before_any_work(inputs, case):
    case(inputs)


@pytest.mark.parametrize(("tile", "overlap", "match"), [
    (200, 16, r"tile must be a positive multiple of 64 .* got 200"),
    (0, 0, "tile must be a positive multiple of 64"),
    (128, 65, r"overlap must be an integer within \[0, tile // 2\] = \[0, 64\], got 65"),
    (128, -1, "overlap must be"),
])
def test_a_tiling_the_stitch_cannot_write_is_refused_before_the_plan(inputs, tmp_path, tile,
                                                                     overlap, match):
    # The stitch writes 64 x 64 EXR tiles: a tile of 200 used to be planned and synthesized in
    # full, then refused at the stitch.
    work = tmp_path / "work"
    with pytest.raises(ValueError, match=match):
        face.synthesize_face(inputs["meso"], inputs["mask"], inputs["exemplars"],
                             out_dir=tmp_path / "out", work_dir=work, tile=tile, overlap=overlap)
    assert not (work / "plan.json").exists() and not list(work.glob("coarse_*"))
    assert not (tmp_path / "out").exists()


def test_exemplar_without_pitch_is_refused(inputs, tmp_path):
    p = imageio.write_exr(
        tmp_path / "nopitch.exr", np.zeros((400, 400), np.float32), kind="image", pixel_size_um=None
    )
    with pytest.raises(InvalidInput, match="pitch is missing"):
        face.resolve_exemplar(p)


def test_cli_synthesize_reports_bad_input_in_one_line(inputs, capsys, tmp_path):
    rc = cli.main(
        [
            "synthesize",
            "--meso",
            str(inputs["meso"]),
            "--mask",
            str(inputs["mask"]),
            "--exemplar",
            f"forehead={inputs['exemplars']['forehead']}",
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no exemplar was given" in err[0]
    assert not (tmp_path / "o").exists()
    rc = cli.main(["synthesize", "--meso", str(inputs["meso"]), "--mask", str(inputs["mask"]),
                   "--exemplar", f"forehead={inputs['exemplars']['forehead']}",
                   "--out", str(tmp_path / "o"), "--tile", "200"])
    assert rc == 2  # the stitch's rule (tiles.check_tiling), before anything is read
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--tile must be a positive multiple of 64" in err[0] and "200" in err[0]
    assert not (tmp_path / "o").exists()
    with pytest.raises(SystemExit) as exc:  # argparse's own one-line refusal
        cli.main(
            [
                "synthesize",
                "--meso",
                str(inputs["meso"]),
                "--mask",
                str(inputs["mask"]),
                "--exemplar",
                "nonsense",
                "--out",
                str(tmp_path / "o"),
            ]
        )
    assert exc.value.code == 2


def test_cli_synthesize_takes_paths_relative_to_the_current_folder(inputs, monkeypatch, capsys):
    """Inputs named relative to where the command runs are found by every stage, the region
    reports at the end included (they read the exemplars from the plan, not from the cwd)."""
    monkeypatch.chdir(inputs["dir"])
    rc = cli.main(["synthesize", "--meso", "meso.exr", "--mask", "mask.png",
                   "--exemplar", "forehead=ex_forehead", "--exemplar", "cheeks=cheek.exr",
                   "--out", "relative-out", "--tile", "128", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    rep = json.loads((inputs["dir"] / "relative-out" / "report.json").read_text())
    assert {r["exemplar"] for r in rep["regions"].values()} >= {"forehead", "cheeks"}
    for e in rep["exemplars"].values():
        assert e["displacement"].startswith(str(inputs["dir"].resolve()))


def test_face_report_gives_the_cutoff_chosen_from_the_scan(result):
    # The procedural face mesostructure is float (no lattice) and smooth at its finest band,
    # so the cut-off is the resolution cut-off, 3.77 scan pixels (issue 14).
    out, rep = result
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk["cutoff"] == rep["cutoff"]
    ch = rep["cutoff"]
    assert ch["source"] == "scan" and ch["quantization_step_um"] is None
    assert rep["cutoff_um"] == pytest.approx(ch["cutoff_um"])
    assert (
        ch["cutoff_um"] >= ch["resolution_cutoff_um"] == pytest.approx(3.7734 * B_PITCH, rel=1e-4)
    )
    assert rep["params"]["cutoff_um"] == pytest.approx(ch["cutoff_um"])
    # Its "scanner-level fine detail" flattens the spectrum's top: a noise floor for the cut-off
    # and so for the guide's signal gain (session 18), k = f^(-1/4) with f >= 0.5 (1.14 here).
    assert ch["noise_floor_from"] == "flattening"
    assert rep["params"]["guide_signal"] == 0.5
    for v in rep["guide_remap"].values():
        assert 1.05 < v["signal_gain"] <= 2**0.25 + 1e-9, rep["guide_remap"]


def test_specks_join_the_nearest_part_and_a_shattered_label_plans_as_one():
    # A speckled mask (an artist's stray brush dots, a noisy landmark mask) or a hostile one
    # used to cost a coarse solve and a tile grid per speck: 2400 isolated dots took 589 s on
    # a 120 x 160 scan. Specks now join the nearest larger part of their label; a label of
    # more than MAX_COMPONENTS larger parts is one component.
    from services.synthesis.face import plan as P

    mask = np.zeros((120, 160), np.uint8)
    mask[10:40, 10:50] = 1  # two forehead parts
    mask[10:40, 100:150] = 1
    mask[45, 20] = mask[47, 140] = mask[44, 142] = 1  # specks near each
    mask[60:120:2, 0:160:2] = 4  # 2400 isolated dots of cheek
    labels = {1: "forehead", 4: "cheeks"}
    comps = P._components(mask, labels, feather_px=4.0)
    fore = [c for c in comps if c["label"] == 1]
    assert [c["area_px"] for c in fore] == [30 * 40 + 1, 30 * 50 + 2]
    assert fore[0]["b_box"][1] > 45 and fore[1]["b_box"][1] > 47  # the specks are inside
    cheek = [c for c in comps if c["label"] == 4]
    assert len(cheek) == 1 and cheek[0]["area_px"] == 30 * 80
    for c in comps:  # every labelled pixel is inside its component's weight
        y0, y1, x0, x1 = c["b_box"]
        sel = mask[y0:y1, x0:x1] == c["label"]
        assert np.all(c["weight"][sel] >= 0.5)
    many = np.zeros((100, 100), np.uint8)
    for k in range(P.MAX_COMPONENTS + 1):  # 17 parts of 9 x 9 pixels
        y, x = divmod(k, 6)
        many[y * 15 : y * 15 + 9, x * 15 : x * 15 + 9] = 4
    assert len(P._components(many, {4: "cheeks"}, 4.0)) == 1
    assert len(P._components(many[:, :45], {4: "cheeks"}, 4.0)) == 9  # 3 x 3: each its own


def test_tiles_where_a_component_has_no_weight_are_left_out_and_nothing_changes(tmp_path,
                                                                               monkeypatch):
    # A disc's box has empty corners: their tiles are not planned, and the output is the same
    # to the bit as with every tile of the box synthesized.
    from services.synthesis.face import plan as P

    ex = {"forehead": imageio.write_exr(
        tmp_path / "f.exr", generate_skin((320, 448), region="forehead", pixel_size_um=EX_PITCH,
                                          seed=2), kind="displacement", pixel_size_um=EX_PITCH)}
    disp, _ = generate_face_mesostructure((96, 96), pixel_size_um=B_PITCH, seed=4)
    yy, xx = np.mgrid[:96, :96]
    mask = (((yy - 48) ** 2 + (xx - 48) ** 2) < 28**2).astype(np.uint8)
    got = {}
    for skip in (True, False):
        if not skip:
            monkeypatch.setattr(P, "_touches", lambda *a: True)
        face.synthesize_face(disp, mask, ex, out_dir=tmp_path / f"o{skip}", meso_pitch_um=B_PITCH,
                             tile=64, overlap=8, work_dir=tmp_path / f"w{skip}", keep_work=True)
        plan = P.load_plan(tmp_path / f"w{skip}")
        got[skip] = (len(plan["items"]), imageio.read_image(tmp_path / f"o{skip}" / "displacement.exr").pixels)
    assert got[True][0] < got[False][0]
    np.testing.assert_array_equal(got[True][1], got[False][1])


def test_a_region_of_specks_is_synthesized_and_its_report_says_why_it_is_not_measured(inputs,
                                                                                     tmp_path):
    # Isolated one-pixel dots never reach full weight (the feather is wider than they are): the
    # region is synthesized as one component and its report says why it has no measures,
    # instead of leaving the region out.
    mask = inputs["mask_array"].copy()
    mask[mask == 4] = 0
    mask[40:64:2, 4:30:2] = 4
    rep = face.synthesize_face(inputs["meso"], mask, inputs["exemplars"], out_dir=tmp_path / "o",
                               tile=128)
    assert "clear of its seams" in rep["regions"]["cheeks"]["skipped"]
    assert "spectrum_distance" in json.dumps(rep["regions"]["forehead"])


def test_a_tile_from_the_scan_rows_it_reads_alone_is_the_tile_from_the_whole_scan(inputs, tmp_path):
    # A worker that did not plan the face fetches only the rows of meso.npy its item reads
    # (plan item "scan_rows", tiles.tile_scan_box): each tile made from those rows alone is the
    # same to the bit, and a rows file one row short is refused, naming the rows.
    import shutil

    from services.synthesis import tiles
    from services.synthesis.face import plan as P

    work = tmp_path / "w"
    disp = generate_face_mesostructure((192, 64), pixel_size_um=B_PITCH, seed=5)[0][:, :48].copy()
    mask = np.zeros((192, 48), np.uint8)
    mask[8:184, 4:44] = 1
    # Two passes at the coarsest level: a tile then reads about half of this tall scan's rows.
    face.synthesize_face(disp, mask, {"forehead": inputs["exemplars"]["forehead"]}, out_dir=tmp_path / "o",
                         meso_pitch_um=B_PITCH, tile=128, overlap=8, work_dir=work, keep_work=True,
                         passes=(2, 1, 1))
    plan = P.load_plan(work)
    meso = np.load(work / "meso.npy")
    rows = [it["scan_rows"] for it in plan["items"]]
    assert all(0 <= r0 < r1 <= meso.shape[0] for r0, r1 in rows)
    assert max(r1 - r0 for r0, r1 in rows) < 0.7 * meso.shape[0], rows  # each reads a part only
    assert any(r0 > 0 for r0, _ in rows) and any(r1 < meso.shape[0] for _, r1 in rows)
    other = tmp_path / "other"
    shutil.copytree(work, other, ignore=shutil.ignore_patterns("meso.npy", "tiles"))
    for it in plan["items"]:
        r0, r1 = it["scan_rows"]
        np.save(other / P.meso_rows_name(it), meso[r0:r1])
        got = tiles.load_tile(face.run_face_tile(other, it["index"]))
        want = tiles.load_tile(P.item_path(work, it["index"]))
        for key in ("band", "coords", "stats", "substats"):
            np.testing.assert_array_equal(got[key], want[key], err_msg=f"item {it['index']} {key}")
    it = max(plan["items"], key=lambda i: i["scan_rows"][0])
    r0, r1 = it["scan_rows"]
    short = tiles.MesoRows(tmp_path / "short.npy", r0 + 1)
    np.save(short.path, meso[r0 + 1 : r1])
    with pytest.raises(ValueError, match=rf"scan rows {r0}\.\.{r1} asked"):
        short.crop((r0, r1, 0, 8))
