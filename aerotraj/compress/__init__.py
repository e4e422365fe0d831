"""Point-cloud compression: the viewpoint filter and codecs behind one `encode` / `decode`.

    from aerotraj.compress import encode, decode, viewpoint_filter
    frame, report = viewpoint_filter(frame)
    data = encode(frame, "high")            # codec="rangeimage" | "rangeimage-zstd" | "draco" | "zstd-float"
    decoded = decode(data)                  # DecodedFrame: points, ring, column, intensity, point_time

Profiles: aerotraj.compress.codec; their rates and errors: `aerotraj bench compress` (docs/measurements.md).
"""

from aerotraj.compress.codec import (
    PROFILES,
    CodecError,
    DecodedFrame,
    codec_names,
    decode,
    encode,
    max_error,
)
from aerotraj.compress.filter import FilterReport, ViewpointFilter, viewpoint_filter, viewpoint_mask

__all__ = [
    "PROFILES", "CodecError", "DecodedFrame", "codec_names", "decode", "encode", "max_error",
    "FilterReport", "ViewpointFilter", "viewpoint_filter", "viewpoint_mask",
]
