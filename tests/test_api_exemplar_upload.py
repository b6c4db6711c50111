"""POST /v1/exemplars: an exemplar folder's files over multipart, checked by
``services.exemplar_import`` as ``microgeo exemplar import`` checks them; a refusal stores
nothing."""

from __future__ import annotations

import numpy as np
import pytest

from services import imageio
from tests.api_fixtures import assert_problem, bearer
from tests.test_client_remote import exemplar_folder


def _parts(folder, **replace):
    out = []
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            name = p.relative_to(folder).as_posix()
            out.append(("files", (name, replace.pop(name, p.read_bytes()))))
    out += [("files", (name, data)) for name, data in replace.items()]
    return out


def test_upload_good_folder(client, tokens, tmp_path):
    folder = exemplar_folder(tmp_path, size=64)
    imageio.write_png(folder / "previews" / "d.png", np.zeros((8, 8), np.float32))
    r = client.post("/v1/exemplars", files=_parts(folder), data={"region": "cheek",
                    "subject_id": "U1"}, headers=bearer(tokens["pipeline"]))
    assert r.status_code == 201, r.text
    ex = r.json()
    assert r.headers["location"] == f"/v1/exemplars/{ex['id']}"
    assert ex["region"] == "cheeks" and ex["subject_id"] == "U1" and ex["pixel_size_um"] == 7.0
    assert set(ex["maps"]) == {"displacement.exr", "specular_albedo.exr", "brdf.json",
                               "previews/d.png"}
    assert ex["previews"] == {"previews/d.png": ex["maps"]["previews/d.png"]}
    assert ex["brdf"]["eta"] == 1.33 and ex["report"]["import"]["folder"] == "upload"
    disp = client.get(f"/v1/artifacts/{ex['maps']['displacement.exr']}/content",
                      headers=bearer(tokens["staff"]))
    assert disp.content == (folder / "displacement.exr").read_bytes()


@pytest.mark.parametrize("case", ["traversal", "no_displacement", "size", "preview", "json",
                                  "region", "twice"])
def test_refused_upload_names_the_file_and_stores_nothing(client, tokens, tmp_path, snapshot,
                                                          case):
    folder = exemplar_folder(tmp_path, size=64)
    data = {"region": "forehead"}
    if case == "traversal":
        parts, want = _parts(folder, **{"../evil.exr": b"x"}), "'../evil.exr' is not a file name"
    elif case == "no_displacement":
        (folder / "displacement.exr").unlink()
        parts, want = _parts(folder), "has no displacement.exr"
    elif case == "size":
        small = imageio.write_exr(tmp_path / "s.exr", np.zeros((32, 32), np.float32),
                                  kind="specular_albedo", pixel_size_um=7.0)
        parts = _parts(folder, **{"specular_albedo.exr": small.read_bytes()})
        want = "specular_albedo.exr: is 32x32, the displacement is 64x64"
    elif case == "preview":
        parts = _parts(folder, **{"previews/x.png": b"<svg onload=alert(1)>"})
        want = "previews/x.png: a preview must be a PNG or JPEG"
    elif case == "json":
        parts, want = _parts(folder, **{"brdf.json": b"[1, 2]"}), "brdf.json: expected a JSON object"
    elif case == "region":
        parts, want, data = _parts(folder), "region:", {"region": "elbow"}
    else:
        parts = _parts(folder) + [("files", ("brdf.json", b"{}"))]
        want = "brdf.json is given twice"
    before = snapshot()
    r = client.post("/v1/exemplars", files=parts, data=data, headers=bearer(tokens["staff"]))
    body = assert_problem(r, 422, contains=want)
    assert "/tmp" not in r.text and "exemplar-" not in r.text  # no server paths
    assert body["errors"][0]["field"] == ("region" if case == "region" else "files")
    assert snapshot() == before


def test_capture_token_may_not_upload(client, tokens, tmp_path):
    folder = exemplar_folder(tmp_path, size=64)
    r = client.post("/v1/exemplars", files=_parts(folder), data={"region": "forehead"},
                    headers=bearer(tokens["capture"]))
    assert_problem(r, 403)
