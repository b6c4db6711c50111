"""``microgeo exemplar import`` / ``services.exemplar_import``: an exemplar folder (SPEC section 5)
registered in the database; a refused folder leaves no row and no stored object."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from services.errors import InvalidInput

H, W = 64, 96


def _folder(root: Path, *, pitch: float | None = 7.0, seed: int = 0) -> Path:
    from services.imageio import write_exr, write_png

    d = root / f"exemplar_{seed}"
    rng = np.random.default_rng(seed)
    disp = rng.normal(scale=20.0, size=(H, W)).astype(np.float32)
    kw = {"pixel_size_um": pitch} if pitch is not None else {}
    write_exr(d / "displacement.exr", disp, kind="displacement", units="um", **kw)
    write_exr(
        d / "specular_albedo.exr",
        np.full((H, W), 0.06, np.float32),
        kind="specular_albedo",
        pixel_size_um=7.0,
        half=True,
    )
    (d / "brdf.json").write_text(
        json.dumps(
            {"lobes": [{"m": 0.15, "weight": 0.88}, {"m": 0.05, "weight": 0.12}], "eta": 1.33}
        )
    )
    write_png(d / "previews" / "displacement.png", np.zeros((8, 8), np.float32))
    return d


@pytest.fixture
def folder(tmp_path) -> Path:
    return _folder(tmp_path)


def _store(settings):
    from services.storage import open_store

    return open_store(settings.store_url)


def test_import_good(workspace, folder, tmp_path):
    from services.db.models import Artifact, Exemplar, Subject
    from services.db.session import session_scope
    from services.exemplar_import import import_exemplar
    from services.synthesis.face import resolve_exemplar
    from workers.inputs import exemplar_folder

    (folder / "notes.txt").write_text("not an exemplar file")
    rec = import_exemplar(folder, region="Cheek", subject="S1")
    assert rec["region"] == "cheeks" and rec["subject_id"] == "S1"
    assert (rec["width"], rec["height"], rec["pixel_size_um"]) == (W, H, 7.0)
    assert set(rec["maps"]) == {
        "displacement.exr",
        "specular_albedo.exr",
        "brdf.json",
        "previews/displacement.png",
    }
    assert rec["ignored"] == ["notes.txt"]
    with session_scope(workspace.database_url) as db:
        ex = db.get(Exemplar, rec["id"])
        assert ex.region == "cheeks" and ex.subject_id == "S1" and ex.job_id is None
        assert ex.brdf["eta"] == 1.33 and ex.maps == rec["maps"]
        assert ex.report["import"]["folder"] == str(folder.resolve())
        assert db.get(Subject, "S1") is not None
        arts = {a.name: a for a in db.query(Artifact).filter(Artifact.exemplar_id == ex.id)}
        assert arts["displacement.exr"].kind == "displacement"
        assert arts["previews/displacement.png"].kind == "preview"
        for a in arts.values():
            assert _store(workspace).exists(a.key)
    # The synthesis job rebuilds the folder from the artifacts, as `synthesize --exemplar` reads it.
    ctx = SimpleNamespace(db_url=workspace.database_url, store=_store(workspace))
    rebuilt = exemplar_folder(ctx, rec["id"], tmp_path / "rebuilt")
    src = resolve_exemplar(rebuilt)
    assert src.pitch_um == 7.0 and src.shape == (H, W) and src.specular_albedo is not None
    disp, _ = src.load()
    from services.imageio import read_image

    assert np.array_equal(disp, read_image(folder / "displacement.exr").pixels)
    # A second import of the same folder is a second exemplar over the same stored objects.
    rec2 = import_exemplar(folder, region="nose")
    assert rec2["id"] != rec["id"] and rec2["subject_id"] == "unknown"


def _no_displacement(d: Path) -> None:
    (d / "displacement.exr").unlink()


def _raw_exr(path: Path, pixels: np.ndarray, **attrs) -> None:
    """An EXR written by another tool (write_exr refuses what these tests need)."""
    import OpenImageIO as oiio

    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], 1, "float")
    for k, v in attrs.items():
        spec.attribute(f"microgeo:{k}", v)
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), spec)
    out.write_image(
        np.ascontiguousarray(pixels, dtype=np.float32).reshape(pixels.shape[0], pixels.shape[1], 1)
    )
    out.close()


def _no_pitch(d: Path) -> None:
    _raw_exr(d / "displacement.exr", np.zeros((H, W)))


def _nan(d: Path) -> None:
    a = np.zeros((H, W), np.float32)
    a[3, 4] = np.nan
    _raw_exr(d / "displacement.exr", a, kind="displacement", pixel_size_um=7.0)


def _pitch_implausible(d: Path) -> None:
    from services.imageio import write_exr

    write_exr(
        d / "displacement.exr",
        np.zeros((H, W), np.float32),
        kind="displacement",
        pixel_size_um=500.0,
        units="um",
    )


def _albedo_size(d: Path) -> None:
    from services.imageio import write_exr

    write_exr(
        d / "specular_albedo.exr",
        np.zeros((H // 2, W), np.float32),
        kind="specular_albedo",
        pixel_size_um=7.0,
    )


def _albedo_nan(d: Path) -> None:
    a = np.full((H, W), 0.06, np.float32)
    a[0, 0] = np.inf
    _raw_exr(d / "specular_albedo.exr", a, kind="specular_albedo", pixel_size_um=7.0)


def _bad_brdf(d: Path) -> None:
    (d / "brdf.json").write_text("{not json")


def _corrupt(d: Path) -> None:
    (d / "displacement.exr").write_bytes(b"not an exr at all")


REFUSALS = [
    (_no_displacement, "cheeks", "has no displacement.exr"),
    (_no_pitch, "cheeks", "displacement.exr: has no microgeo:pixel_size_um"),
    (_nan, "cheeks", "displacement.exr: contains 1 NaN or Inf"),
    (_pitch_implausible, "cheeks", "displacement.exr: microgeo:pixel_size_um 500 is not"),
    (_albedo_size, "cheeks", "specular_albedo.exr: is 96x32, the displacement is 96x64"),
    (_albedo_nan, "cheeks", "specular_albedo.exr: contains 1 NaN or Inf"),
    (_bad_brdf, "cheeks", "brdf.json: not valid JSON"),
    (_corrupt, "cheeks", "displacement.exr: not a readable image"),
    (None, "ear", "region: 'ear' is not a known region"),
]


@pytest.mark.parametrize("spoil,region,message", REFUSALS, ids=[m for _, _, m in REFUSALS])
def test_refusals_leave_nothing(workspace, folder, snapshot, spoil, region, message):
    from services.exemplar_import import import_exemplar

    import_exemplar(
        _folder(folder.parent, seed=1), region="chin", subject="S0"
    )  # something already there
    before = snapshot()
    if spoil is not None:
        spoil(folder)
    with pytest.raises(InvalidInput) as err:
        import_exemplar(folder, region=region, subject="NEW")
    assert message in str(err.value)
    assert snapshot() == before


def test_missing_folder(workspace, tmp_path, snapshot):
    from services.exemplar_import import import_exemplar

    before = snapshot()
    with pytest.raises(InvalidInput, match="no such folder"):
        import_exemplar(tmp_path / "nowhere", region="nose")
    assert snapshot() == before


def test_failure_while_storing_removes_new_objects(workspace, folder, snapshot, monkeypatch):
    """A failure after the files went to the store (the database refuses) takes them out again,
    but never an object that was there before."""
    import services.exemplar_import as imp

    shared = _folder(folder.parent, seed=1)
    shutil.copyfile(folder / "specular_albedo.exr", shared / "specular_albedo.exr")  # same bytes
    imp.import_exemplar(shared, region="chin")
    before = snapshot()

    def boom(path):
        raise RuntimeError("database went away (test)")

    monkeypatch.setattr(imp, "_content_type", boom)
    with pytest.raises(RuntimeError, match="went away"):
        imp.import_exemplar(folder, region="nose", subject="NEW")
    assert snapshot() == before


def test_cli(workspace, folder, capsys):
    from microgeo.cli import main

    assert main(["exemplar", "import", str(folder), "--region", "forehead", "--subject", "P"]) == 0
    out = capsys.readouterr()
    ex_id = out.out.strip().splitlines()[-1]
    assert len(ex_id) == 32 and "forehead of P" in out.err
    assert main(["exemplar", "import", str(folder), "--region", "chin", "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["region"] == "chin" and "displacement.exr" in rec["maps"]
    (folder / "displacement.exr").unlink()
    assert main(["exemplar", "import", str(folder), "--region", "chin"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "has no displacement.exr" in err


def test_listed_by_the_api(workspace, folder, client, tokens):
    from services.exemplar_import import import_exemplar

    rec = import_exemplar(folder, region="temple", subject="S9")
    r = client.get(
        "/v1/exemplars",
        params={"subject": "S9", "region": "temples"},
        headers={"Authorization": f"Bearer {tokens['staff']}"},
    )
    assert r.status_code == 200
    items = r.json()["items"]
    assert [i["id"] for i in items] == [rec["id"]]
    assert (
        "displacement.png" in items[0]["previews"]
        or "previews/displacement.png" in items[0]["previews"]
    )


def _symlinked_preview(d: Path) -> None:
    (d / "previews" / "x.png").symlink_to("/etc/hostname")


def _symlinked_folder(d: Path) -> None:
    (d / "previews" / "etc").symlink_to("/etc", target_is_directory=True)


def _symlinked_map(d: Path) -> None:
    (d / "brdf.json").unlink()
    (d / "brdf.json").symlink_to("/etc/hostname")


def _html_preview(d: Path) -> None:
    (d / "previews" / "x.png").write_bytes(b"<!doctype html><script>alert(1)</script>")


def _svg_preview(d: Path) -> None:
    (d / "previews" / "x.jpg").write_bytes(b'<svg xmlns="http://www.w3.org/2000/svg"></svg>')


UNSAFE = [
    (_symlinked_preview, "previews/x.png is a symbolic link"),
    (_symlinked_folder, "previews/etc is a symbolic link"),
    (_symlinked_map, "brdf.json is a symbolic link"),
    (_html_preview, "x.png: a preview must be a PNG or JPEG image"),
    (_svg_preview, "x.jpg: a preview must be a PNG or JPEG image"),
]


@pytest.mark.parametrize("spoil,message", UNSAFE, ids=[m for _, m in UNSAFE])
def test_symlinks_and_non_image_previews_are_refused(workspace, folder, snapshot, spoil, message):
    from services.exemplar_import import import_exemplar

    before = snapshot()
    spoil(folder)
    with pytest.raises(InvalidInput) as err:
        import_exemplar(folder, region="cheeks", subject="NEW")
    assert message in str(err.value)
    assert snapshot() == before


def test_preview_content_type_comes_from_its_bytes(workspace, folder):
    from services.db.models import Artifact
    from services.db.session import session_scope
    from services.exemplar_import import import_exemplar

    png = (folder / "previews" / "displacement.png").read_bytes()
    (folder / "previews" / "named.jpg").write_bytes(png)  # a PNG named .jpg
    (folder / "previews" / "photo.png").write_bytes(b"\xff\xd8\xff\xe0" + b"\0" * 100)  # JPEG magic
    import_exemplar(folder, region="cheeks", subject="S9")
    with session_scope(workspace.database_url) as db:
        types = {a.name: a.content_type for a in db.query(Artifact).filter(Artifact.kind == "preview")}
    assert types == {"previews/displacement.png": "image/png", "previews/named.jpg": "image/png",
                     "previews/photo.png": "image/jpeg"}
