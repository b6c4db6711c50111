"""Deliverables beside the EXR maps: ``.tx`` textures for renderers (OpenImageIO's
``make_texture``, as ``maketx`` makes them), tiled and mipmapped, tagged with their colour space;
UDIM tiles (``udim/<map>.<UDIM>.exr``, ``services.exr_tiles.write_udim``), each with its ``.tx``
when both are asked.

A ``.tx`` here is a tiled, mip-mapped OpenEXR (``maketx:fileformatname=exr``, 64x64 tiles, ZIP,
a box-filtered pyramid down to 1x1), so float maps stay float and every attribute of the source
map (``microgeo:kind``, ``microgeo:pixel_size_um``, ``microgeo:source``, its fixed ``DateTime``)
is kept: identical maps give identical bytes, so content addresses stay put. The source is read
through OpenImageIO's image cache, never whole, so a 16K map costs tiles, not gigabytes.

Colour spaces (``oiio:ColorSpace``, OpenImageIO's colour interop ids): albedo maps are
scene-linear, ``lin_rec709_scene`` (Rec.709 primaries) or ``lin_ap1_scene`` (ACEScg) as asked;
displacement, normals and every other data map ``data`` (raw: no colour transform), SPEC
section 2.

Example::

    >>> make_tx("out/specular_albedo.exr", "out/specular_albedo.tx",  # doctest: +SKIP
    ...         colorspace="lin_rec709_scene")
"""

from __future__ import annotations

import os
from pathlib import Path

from services.errors import InvalidInput

DELIVERABLES = ("exr", "tx", "udim")
#: Maps cut into UDIM tiles with ``udim`` (as ``microgeo synthesize --udim`` cuts them).
UDIM_MAPS = ("displacement.exr", "specular_albedo.exr", "normals.exr")
ALBEDO_COLORSPACES = ("lin_rec709_scene", "lin_ap1_scene")
DATA_COLORSPACE = "data"
#: Maps that get a ``.tx`` beside them, and whether they hold colour (albedo) or data.
TX_MAPS = {
    "displacement.exr": False,
    "normals.exr": False,
    "specular_albedo.exr": True,
    "diffuse_albedo.exr": True,
    "single_scatter_albedo.exr": True,
}
TILE = 64


def make_tx(src: str | os.PathLike, dest: str | os.PathLike, *, colorspace: str) -> Path:
    """Write ``dest`` (a tiled, mip-mapped EXR texture) from the map ``src``.

    Parameters
    ----------
    src : path
        An EXR map (any channels).
    dest : path
        The ``.tx`` to write (through a temporary name, renamed when complete).
    colorspace : str
        ``oiio:ColorSpace`` of the texture: one of ``ALBEDO_COLORSPACES`` or ``"data"``.

    Returns
    -------
    Path
        ``dest``.
    """
    import OpenImageIO as oiio

    if colorspace not in (*ALBEDO_COLORSPACES, DATA_COLORSPACE):
        raise ValueError(
            f"colorspace: {colorspace!r} is not one of {', '.join(ALBEDO_COLORSPACES)}, data"
        )
    dest = Path(dest)
    tmp = dest.with_name(f".{dest.name}.part")
    cfg = oiio.ImageSpec()
    cfg.attribute("maketx:fileformatname", "exr")
    cfg.attribute("maketx:filtername", "box")
    cfg.attribute("compression", "zip")
    cfg.attribute("tile_width", TILE)
    cfg.attribute("tile_height", TILE)
    cfg.attribute("oiio:ColorSpace", colorspace)
    # The map's own tag (OpenEXR's colorInteropID, which OpenImageIO reads as oiio:ColorSpace;
    # every map microgeo writes has one, by its kind) wins over cfg's. Where it differs (ACEScg
    # asked) the map is read and retagged in memory; otherwise make_texture reads the file
    # itself. The values are never converted: the tag says what they already are.
    source: str | oiio.ImageBuf = str(src)
    buf = oiio.ImageBuf(str(src))
    if buf.spec().getattribute("oiio:ColorSpace") != colorspace:
        if not buf.read(0, 0, True):
            raise InvalidInput(f"{Path(src).name}: {buf.geterror()}")
        buf.specmod().erase_attribute("colorInteropID")
        buf.specmod().attribute("oiio:ColorSpace", colorspace)
        source = buf
    try:
        if not oiio.ImageBufAlgo.make_texture(oiio.MakeTxTexture, source, str(tmp), cfg):
            raise InvalidInput(f"{Path(src).name}: make_texture failed: {oiio.geterror()}")
        os.chmod(tmp, 0o644)
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)
    return dest


def check_deliverables(values: list[str] | None) -> list[str]:
    """The asked deliverables, checked (``exr`` is always there: the maps themselves)."""
    out = ["exr"]
    for v in values or []:
        if v not in DELIVERABLES:
            raise ValueError(f"deliverables: {v!r} is not one of {', '.join(DELIVERABLES)}")
        if v not in out:
            out.append(v)
    return out


def udim_tile_size(width: int, height: int, udim_size: int | None = None) -> int:
    """The UDIM tile side for a ``width`` x ``height`` map: ``udim_size``, or as ``microgeo
    synthesize --udim`` picks it (``max(1024, width // 4)``: 4096 for a 16K map). Raises
    ``ValueError`` when the map is not a whole number of tiles or needs more than 10 a row."""
    size = udim_size or max(1024, width // 4)
    if width % size or height % size:
        raise ValueError(f"udim_size: a {width}x{height} map is not a whole number of "
                         f"{size}-pixel UDIM tiles")
    if width // size > 10:
        raise ValueError(f"udim_size: a UDIM row holds 10 tiles, {width // size} would be needed")
    return size


def write_deliverables(
    folder: str | os.PathLike,
    deliverables: list[str] | None,
    *,
    albedo_colorspace: str = "lin_rec709_scene",
    udim_size: int | None = None,
) -> list[Path]:
    """Beside the maps in ``folder``, the deliverables asked for: ``tx`` beside each map of
    ``TX_MAPS``, ``udim`` tiles of ``UDIM_MAPS`` in ``folder/udim`` (with ``tx`` each tile's
    ``.tx`` too); returns the files written."""
    from services.exr_tiles import image_info, write_udim

    asked = check_deliverables(deliverables)
    if albedo_colorspace not in ALBEDO_COLORSPACES:
        raise ValueError(
            f"albedo_colorspace: {albedo_colorspace!r} is not one of {', '.join(ALBEDO_COLORSPACES)}"
        )
    root = Path(folder)
    out: list[Path] = []

    def tx(src: Path, name: str) -> None:
        cs = albedo_colorspace if TX_MAPS.get(name) else DATA_COLORSPACE
        out.append(make_tx(src, src.with_suffix(".tx"), colorspace=cs))

    if "tx" in asked:
        for name in TX_MAPS:
            if (root / name).is_file():
                tx(root / name, name)
    if "udim" in asked:
        for name in UDIM_MAPS:
            src = root / name
            if not src.is_file():
                continue
            info = image_info(src)
            size = udim_tile_size(info["width"], info["height"], udim_size)
            stem = name.removesuffix(".exr")
            tiles = write_udim(root / "udim" / f"{stem}.<UDIM>.exr", src, udim_size=size)
            out.extend(tiles)
            if "tx" in asked:
                for t in tiles:
                    tx(t, name)
    return out
