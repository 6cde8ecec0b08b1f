"""Shard members: one table reads and writes them; nothing is ever unpickled; headers read true."""

import io

import cv2
import numpy as np
import pytest
import simplejpeg

from pipeline.storage.members import MemberError, decode_image_into, decode_member, encode_member, image_shape
from pipeline.storage.members.headers import jpeg_size, png_size


@pytest.mark.parametrize("array", [np.arange(12, dtype=np.float16).reshape(3, 4), np.array(2.5),
                                   np.asfortranarray(np.arange(6).reshape(2, 3)),
                                   np.zeros((2, 3, 4), np.int8)])
def test_npy_round_trip(array):
    buf = io.BytesIO()
    np.save(buf, array)
    out = decode_member("grd_dino.npy", buf.getvalue())
    assert out.dtype == array.dtype and np.array_equal(out, array)


def test_pickles_are_refused():
    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(MemberError, match="pickle"):
        decode_member("x.npy", buf.getvalue())
    with pytest.raises(MemberError, match="pickle"):
        decode_member("x.pickle", b"\x80\x04K\x01.")


@pytest.mark.parametrize("ext, channels", [("pano.jpg", 3), ("sat.jpg", 1), ("sat.png", 3)])
def test_images_decoded_into_a_slot_equal_opencvs_rgb_decode(ext, channels):
    """The stream's decode (libjpeg-turbo straight into the batch slot) gives OpenCV's pixels,
    RGB order, greyscale expanded; the slot's shape comes from the header alone."""
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 255, (48, 80, 3), dtype=np.uint8), (5, 5), 0)
    if channels == 1:
        image = image[..., 0]
    data = cv2.imencode("." + ext.rsplit(".", 1)[1], image)[1].tobytes()
    slot = np.full(image_shape(ext, data), 7, np.uint8)
    assert slot.shape == (48, 80, 3)
    decode_image_into(ext, data, slot)
    assert np.array_equal(slot, decode_member(ext, data, rgb=True))


def test_an_image_of_another_size_than_its_slot_is_refused():
    data = cv2.imencode(".jpg", np.zeros((40, 60, 3), np.uint8))[1].tobytes()
    with pytest.raises(MemberError, match="60 x 40, expected 64 x 40"):
        decode_image_into("pano.jpg", data, np.empty((40, 64, 3), np.uint8))
    with pytest.raises(MemberError, match="no readable image header"):
        image_shape("pano.jpg", data[:2] + b"not a jpeg")


@pytest.mark.parametrize("ext, value", [
    ("json", {"b": 1, "a": [1.5, "x"]}),
    ("sat.png", np.random.default_rng(1).integers(0, 255, (20, 30, 3), dtype=np.uint8)),
    ("grd_dino.npy", np.arange(24, dtype=np.float16).reshape(2, 3, 4)),
    ("cvfm.npz", {"sat_x_dpx": np.arange(6, dtype=np.int16).reshape(2, 3), "valid": np.ones((2, 3), np.uint8)}),
])
def test_every_lossless_format_reads_back_what_it_wrote(ext, value):
    """One table serves both sides: what encode_member writes, decode_member gives back exactly."""
    out = decode_member(ext, encode_member(ext, value))
    if isinstance(value, dict) and ext != "json":
        assert list(out) == list(value) and all(np.array_equal(out[k], value[k]) for k in value)
    else:
        assert np.array_equal(out, value) if isinstance(value, np.ndarray) else out == value


def test_jpeg_members_keep_their_size_and_quality_setting():
    yy, xx = np.mgrid[0:40, 0:56]
    image = np.stack([xx * 4, yy * 6, (xx + yy) * 2], -1).astype(np.uint8)
    low, high = (encode_member("pano.jpg", image, {"jpeg_quality": q}) for q in (30, 95))
    assert len(low) < len(high)
    decoded = decode_member("pano.jpg", high)
    assert decoded.shape == image.shape and np.abs(decoded.astype(int) - image).mean() < 3


def test_unknown_extensions_name_the_known_ones():
    with pytest.raises(MemberError, match=r"member \.x\.tiff has an unknown extension \(known: json, jpg"):
        decode_member("x.tiff", b"")
    with pytest.raises(MemberError, match="pickle"):
        encode_member("x.pth", {"a": 1})


@pytest.mark.parametrize("progressive", [False, True])
def test_the_header_parser_agrees_with_libjpeg_turbo(progressive):
    """Batch slots are sized by our header walk; it must read what the decoder will produce."""
    image = np.random.default_rng(3).integers(0, 255, (33, 71, 3), dtype=np.uint8)
    data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)])[1].tobytes()
    height, width, _, _ = simplejpeg.decode_jpeg_header(data)
    assert jpeg_size(data) == (height, width) == (33, 71)
    assert png_size(encode_member("png", image)) == (33, 71)
    assert jpeg_size(b"\x89PNG") is None and png_size(data) is None


def test_npy_headers_parsed_once_per_field_still_refuse_and_read_every_version():
    """The header parse is cached by its bytes: a pickle is refused every time, version 2 headers
    read, and bytes cut inside the header fail as numpy's reader fails."""
    objects = io.BytesIO()
    np.save(objects, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    for _ in range(2):
        with pytest.raises(MemberError, match="pickle"):
            decode_member("x.npy", objects.getvalue())
    array = np.arange(10, dtype=np.int32).reshape(2, 5)
    v2 = io.BytesIO()
    np.lib.format.write_array(v2, array, version=(2, 0))
    for data in (v2.getvalue(), encode_member("npy", array), encode_member("npy", array)):
        out = decode_member("a.npy", data)
        assert np.array_equal(out, array) and not out.flags.writeable
    with pytest.raises(ValueError):
        decode_member("a.npy", encode_member("npy", array)[:20])


def _npy_header(shape, dtype="<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def test_an_npz_that_declares_more_than_it_holds_is_refused_unallocated():
    """A 100 kB .npz whose array header declares 20 GB: refused from the header, in bounded memory;
    an honest but oversized array is refused by the bound, a right-sized one decodes."""
    import tracemalloc
    import zipfile

    from pipeline.storage.members import MemberError, read_npz

    lying = io.BytesIO()
    with zipfile.ZipFile(lying, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("field.npy", _npy_header((50_000, 50_000)) + bytes(100_000))
    tracemalloc.start()
    with pytest.raises(MemberError, match=r"declares \(50000, 50000\) float64 \(20000000000 bytes\)"):
        read_npz(lying.getvalue(), "member .cvfm.npz")
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 5 << 20, peak
    honest = io.BytesIO()
    np.savez_compressed(honest, field=np.zeros((1024, 1024)), small=np.arange(3))
    with pytest.raises(MemberError, match="more than the 1048576 bytes"):
        read_npz(honest.getvalue(), "x.npz", max_array_bytes=1 << 20)
    arrays = read_npz(honest.getvalue(), "x.npz")
    assert arrays["field"].shape == (1024, 1024) and list(arrays["small"]) == [0, 1, 2]
    objects = io.BytesIO()
    with zipfile.ZipFile(objects, "w") as z:
        z.writestr("o.npy", _npy_header((1,), "|O") + b"x" * 8)
    with pytest.raises(MemberError, match="Python objects"):
        read_npz(objects.getvalue(), "o.npz")


def test_a_lying_prediction_file_is_refused_by_the_dense_loader(tmp_path):
    """--dense and --ground-depth files (pipeline.commands.evaluate_matches.load_dense) are read the same way."""
    import zipfile

    from pipeline.storage.match_files import load_dense
    from pipeline.storage.members import MemberError

    bomb = tmp_path / "dense.npz"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("Chicago_x.npy", _npy_header((100_000, 100_000, 2), "<f4") + bytes(64))
    with pytest.raises(MemberError, match=f"{bomb}: Chicago_x.npy declares"):
        load_dense(str(bomb))
