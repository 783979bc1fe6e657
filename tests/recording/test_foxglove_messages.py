"""The Foxglove messages of a recording: the hand-written RawImage reader held equal to foxglove-sdk's encoding."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from wmr_hil.errors import MessageError
from wmr_hil.messages import ImageMsg
from wmr_hil.recording.foxglove_messages import (
    MAX_STAMP_NS,
    RAW_IMAGE,
    decode_raw_image,
    image_from_raw_image,
    protobuf_fields,
    raw_image_message,
    schema,
)

foxglove = pytest.importorskip("foxglove.messages", reason="foxglove-sdk writes the recordings (the view extra)")


@given(
    stamp_ns=st.integers(0, MAX_STAMP_NS - 1),
    width=st.integers(0, 40),
    height=st.integers(0, 30),
    frame_id=st.text(max_size=12),
    seed=st.integers(0, 2**32 - 1),
)
def test_decode_raw_image_reads_what_foxglove_sdk_wrote(stamp_ns, width, height, frame_id, seed) -> None:
    pixels = np.random.default_rng(seed).integers(0, 256, width * height, dtype=np.uint8).tobytes()
    encoded = foxglove.RawImage(
        timestamp=foxglove.Timestamp(stamp_ns // 10**9, stamp_ns % 10**9),
        frame_id=frame_id,
        width=width,
        height=height,
        encoding="mono8",
        step=width,
        data=pixels,
    ).encode()
    got = decode_raw_image(encoded)
    assert got.stamp_ns == stamp_ns and got.frame_id == frame_id
    assert (got.width, got.height, got.encoding, got.step, got.data) == (width, height, "mono8", width, pixels)


def test_an_image_round_trips_through_raw_image() -> None:
    msg = ImageMsg(1_700_000_000_123_456_789, 42, 3, 16, 8, bytes(range(128)))
    fields = decode_raw_image(raw_image_message(msg, "cam0"))
    assert fields.frame_id == "cam0" and image_from_raw_image(fields, 42, 3) == msg


def test_a_truncated_or_foreign_raw_image_is_a_message_error() -> None:
    data = raw_image_message(ImageMsg(1, 1, 0, 8, 8, bytes(64)), "cam0")
    for cut in (1, 5, len(data) - 3):
        with pytest.raises(MessageError):
            fields = decode_raw_image(data[:cut])
            image_from_raw_image(fields, 1, 0)
    rgb = foxglove.RawImage(width=2, height=1, encoding="rgb8", step=6, data=bytes(6)).encode()
    with pytest.raises(MessageError, match="rgb8"):
        image_from_raw_image(decode_raw_image(rgb), 1, 0)
    with pytest.raises(MessageError, match="wire type"):
        list(protobuf_fields(b"\x0b"))  # field 1, wire type 3 (a group)


def test_the_schema_is_foxglove_sdks_file_descriptor_set() -> None:
    s = schema(RAW_IMAGE)
    assert (s.name, s.encoding) == ("foxglove.RawImage", "protobuf")
    assert s.data == bytes(foxglove.RawImage.get_schema().data)
