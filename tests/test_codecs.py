"""Members decode without ever unpickling."""

import io

import numpy as np
import pytest

from pipeline.codecs import MemberError, decode_member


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
