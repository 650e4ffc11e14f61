"""Voxel size of CT stacks (jamjax.physical.ct.read_stack / write_stack): ImageJ, OME and plain TIFF metadata,
unit conversion, refusal of anisotropic voxels and the resampling path."""

import numpy as np
import pytest
import tifffile

from jamjax.physical import ct


def _ramp(shape=(10, 12, 14)):
    """Grey value 10 z + y: linear, so trilinear resampling reproduces it exactly."""
    z, y, _ = np.indices(shape)
    return (10 * z + y).astype(np.uint8)


def _imagej(path, data, xy_um_per_px, spacing, unit="um"):
    xr, yr = xy_um_per_px
    md = {"unit": unit, "axes": "ZYX"}
    if spacing is not None:
        md["spacing"] = spacing
    tifffile.imwrite(path, data, imagej=True, resolution=(1.0 / xr, 1.0 / yr), metadata=md)
    return path


@pytest.mark.parametrize(
    "unit,per_px,expected_um",
    [("um", 6.5, 6.5), ("micron", 13.0, 13.0), ("\\u00B5m", 2.0, 2.0), ("mm", 0.013, 13.0), ("nm", 650.0, 0.65)],
)
def test_isotropic_imagej_units(tmp_path, unit, per_px, expected_um):
    p = _imagej(tmp_path / "s.tif", _ramp(), (per_px, per_px), per_px, unit=unit)
    fv = ct.voxel_size_from_tiff(p)
    assert fv.zyx_um == pytest.approx((expected_um,) * 3, rel=1e-6)
    st = ct.read_stack(p)
    assert st.voxel_size_um == pytest.approx(expected_um, rel=1e-6)
    assert st.resampled_from_shape is None and st.data.shape == (10, 12, 14)


def test_anisotropic_spacing_is_refused_then_resampled(tmp_path, capsys):
    data = _ramp()
    p = _imagej(tmp_path / "aniso.tif", data, (13.0, 13.0), 26.0)
    assert ct.voxel_size_from_tiff(p).zyx_um == pytest.approx((26.0, 13.0, 13.0))
    with pytest.raises(ct.VoxelSizeError) as err:
        ct.read_stack(p)
    msg = str(err.value)
    assert "(z, y, x) = (26, 13, 13) um" in msg and "--resample-isotropic" in msg and "not cubic" in msg
    # an explicit cubic voxel size cannot paper over anisotropic metadata
    with pytest.raises(ct.VoxelSizeError, match="cannot override"):
        ct.read_stack(p, 13.0)
    with pytest.raises(ct.VoxelSizeError, match="cannot override"):
        ct.read_stack(p, 13.0, resample_isotropic=True)
    capsys.readouterr()
    st = ct.read_stack(p, resample_isotropic=True)
    # z: 10 planes 26 um apart span 234 um -> 19 planes 13 um apart; y and x untouched
    assert st.data.shape == (19, 12, 14)
    assert st.voxel_size_um == pytest.approx(13.0)
    assert st.resampled_from_shape == (10, 12, 14)
    assert st.data.dtype == np.uint8
    z, y, _ = np.indices(st.data.shape)
    np.testing.assert_array_equal(st.data, 5 * z + y)  # plane j sits at 13 j um = input plane j / 2
    err_text = capsys.readouterr().err
    assert "resampled" in err_text and "(10, 12, 14) -> (19, 12, 14)" in err_text


def test_different_x_and_y_resolution(tmp_path):
    data = _ramp((6, 8, 9))
    p = _imagej(tmp_path / "xy.tif", data, (13.0, 10.0), 13.0)
    fv = ct.voxel_size_from_tiff(p)
    assert (fv.z_um, fv.y_um, fv.x_um) == pytest.approx((13.0, 10.0, 13.0))
    with pytest.raises(ct.VoxelSizeError, match=r"\(z, y, x\) = \(13, 10, 13\) um"):
        ct.read_stack(p)
    st = ct.read_stack(p, resample_isotropic=True)
    # to 10 um: z and x spans of 65 um and 104 um hold 7 and 11 voxel centres; y keeps its 8
    assert st.data.shape == (7, 8, 11)
    assert st.voxel_size_um == pytest.approx(10.0)


def test_ome_physical_size(tmp_path):
    data = _ramp((5, 6, 7))
    iso = tmp_path / "iso.ome.tif"
    md = {"axes": "ZYX", "PhysicalSizeX": 0.013, "PhysicalSizeXUnit": "mm", "PhysicalSizeY": 13.0}
    # Y without a unit: the OME schema's default (um); Z in nm
    tifffile.imwrite(iso, data, ome=True, metadata=md | {"PhysicalSizeZ": 13000.0, "PhysicalSizeZUnit": "nm"})
    fv = ct.voxel_size_from_tiff(iso)
    assert fv.zyx_um == pytest.approx((13.0, 13.0, 13.0)) and fv.source.startswith("OME")
    assert ct.read_stack(iso).voxel_size_um == pytest.approx(13.0)
    aniso = tmp_path / "aniso.ome.tif"
    tifffile.imwrite(aniso, data, ome=True, metadata=md | {"PhysicalSizeZ": 39.0, "PhysicalSizeZUnit": "µm"})
    with pytest.raises(ct.VoxelSizeError, match=r"\(39, 13, 13\) um"):
        ct.read_stack(aniso)
    st = ct.read_stack(aniso, resample_isotropic=True)
    assert st.data.shape == (13, 6, 7) and st.voxel_size_um == pytest.approx(13.0)
    # OME without a z size: x and y known, so an explicit cubic voxel size is asked for
    noz = tmp_path / "noz.ome.tif"
    tifffile.imwrite(noz, data, ome=True, metadata=md)
    with pytest.raises(ct.VoxelSizeError, match="--voxel-um 13"):
        ct.read_stack(noz)
    assert ct.read_stack(noz, 13.0).voxel_size_um == 13.0


def test_plain_tiff_resolution_units(tmp_path):
    data = _ramp((4, 5, 6))
    cm = tmp_path / "cm.tif"
    tifffile.imwrite(
        cm, data, resolution=(1e4 / 13.0, 1e4 / 13.0), resolutionunit="CENTIMETER", photometric="minisblack"
    )
    fv = ct.voxel_size_from_tiff(cm)
    assert fv.z_um is None and fv.y_um == pytest.approx(13.0) and fv.x_um == pytest.approx(13.0)
    with pytest.raises(ct.VoxelSizeError, match="no z spacing"):
        ct.read_stack(cm)
    assert ct.read_stack(cm, 13.0).voxel_size_um == 13.0
    inch = tmp_path / "inch.tif"
    tifffile.imwrite(inch, data, resolution=(2540.0, 2540.0), resolutionunit="INCH", photometric="minisblack")
    fv = ct.voxel_size_from_tiff(inch)
    assert fv.x_um == pytest.approx(10.0) and fv.y_um == pytest.approx(10.0)
    # 72 dpi is what image writers store by default: not a voxel size
    dpi = tmp_path / "dpi.tif"
    tifffile.imwrite(dpi, data, resolution=(72.0, 72.0), resolutionunit="INCH", photometric="minisblack")
    assert ct.voxel_size_from_tiff(dpi).zyx_um == (None, None, None)
    with pytest.raises(ct.VoxelSizeError, match="72 dpi"):
        ct.read_stack(dpi)
    plain = tmp_path / "plain.tif"
    tifffile.imwrite(plain, data, photometric="minisblack")
    with pytest.raises(ct.VoxelSizeError, match="voxel size unknown"):
        ct.read_stack(plain)


def test_uncalibrated_or_unknown_imagej_unit(tmp_path):
    p = _imagej(tmp_path / "px.tif", _ramp(), (1.0, 1.0), 1.0, unit="pixel")
    with pytest.raises(ct.VoxelSizeError, match="uncalibrated"):
        ct.read_stack(p)
    q = _imagej(tmp_path / "furlong.tif", _ramp(), (1.0, 1.0), 1.0, unit="furlong")
    with pytest.raises(ct.VoxelSizeError, match="furlong"):
        ct.read_stack(q)


def test_explicit_voxel_size_overrides_isotropic_metadata(tmp_path, capsys):
    p = _imagej(tmp_path / "s.tif", _ramp(), (13.0, 13.0), 13.0)
    capsys.readouterr()
    assert ct.read_stack(p, 10.0).voxel_size_um == 10.0
    assert "using the 10 um given" in capsys.readouterr().err
    assert ct.read_stack(p, 13.0).voxel_size_um == 13.0
    assert capsys.readouterr().err == ""
    with pytest.raises(ct.VoxelSizeError, match="positive"):
        ct.read_stack(p, -1.0)


def test_imagej_stack_without_spacing(tmp_path):
    p = _imagej(tmp_path / "nospacing.tif", _ramp(), (13.0, 13.0), None)
    with pytest.raises(ct.VoxelSizeError, match="spacing"):
        ct.read_stack(p)
    assert ct.read_stack(p, 13.0).voxel_size_um == 13.0


def test_slice_folder_takes_xy_from_slices_and_needs_z(tmp_path):
    d = tmp_path / "slices"
    d.mkdir()
    for i, sl in enumerate(_ramp((4, 5, 6))):
        tifffile.imwrite(d / f"s_{i}.tif", sl, imagej=True, resolution=(1 / 13.0, 1 / 13.0), metadata={"unit": "um"})
    with pytest.raises(ct.VoxelSizeError, match="--voxel-um 13"):
        ct.read_stack(d)
    st = ct.read_stack(d, 13.0)
    assert st.data.shape == (4, 5, 6) and st.file_voxel_zyx_um[1:] == pytest.approx((13.0, 13.0))


@pytest.mark.parametrize("vox", [13.0, 0.65, 130.0, 1.0 / 3.0])
def test_write_stack_round_trip_tags(tmp_path, vox):
    data = _ramp((3, 4, 5))
    p = ct.write_stack(tmp_path / "w.tif", data, vox)
    with tifffile.TiffFile(p) as tif:
        page = tif.pages.first
        assert int(page.tags["ResolutionUnit"].value) == int(tifffile.RESUNIT.MICROMETER)
        xr, yr = page.get_resolution()
        assert 1 / xr == pytest.approx(vox, rel=1e-6) and 1 / yr == pytest.approx(vox, rel=1e-6)
        assert tif.imagej_metadata["spacing"] == pytest.approx(vox) and tif.imagej_metadata["unit"] == "um"
    st = ct.read_stack(p)
    assert st.voxel_size_um == pytest.approx(vox, rel=1e-6)
    np.testing.assert_array_equal(st.data, data)


def test_resample_to_isotropic_direct():
    data = np.zeros((4, 4, 4), np.float32)
    data[2] = 1.0
    out, t = ct.resample_to_isotropic(data, (20.0, 10.0, 10.0))
    assert t == 10.0 and out.shape == (7, 4, 4) and out.dtype == np.float32
    # output plane j sits at input plane j / 2: the bright input plane 2 is output plane 4, planes 3 and 5
    # lie halfway to its dark neighbours
    np.testing.assert_allclose(out[:, 0, 0], [0, 0, 0, 0.5, 1, 0.5, 0])
    with pytest.raises(ValueError):
        ct.resample_to_isotropic(data, (0.0, 10.0, 10.0))
