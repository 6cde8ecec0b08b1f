"""Members decode without ever unpickling."""

import io

import cv2
import numpy as np
import pytest

from pipeline.codecs import MemberError, decode_image_into, decode_member, image_shape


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
