"""The one place that owns the `.mwv` magic, format version and every on-wire enum.

Values are explicit and never renumbered; new values are only ever added. The encoder writes
the newest version; the decoder checks magic, major and minor separately (see docs/format.md).
"""

from __future__ import annotations

from enum import IntEnum

MAGIC = b"MWV1"
"""First 4 bytes of every `.mwv` stream."""

VERSION_MAJOR = 1
"""Incompatible changes bump the major version; a decoder rejects any other major."""

VERSION_MINOR = 3
"""Compatible additions bump the minor; a decoder rejects a minor newer than its own.
1.1 added segments (ChunkType.SEGMENT, the 32-byte HEADER); 1.2 quality layers
(ChunkType.LAYER, LayerKind, docs/format.md 11) and overlapping segments (the SEGMENT overlap
field, docs/format.md 10.9); 1.3 (in progress, docs/format.md 9.1) has the 1.2 layout so far;
1.0, 1.1 and 1.2 streams still decode."""


class ChunkType(IntEnum):
    """Chunk type byte."""

    HEADER = 1
    CONNECTIVITY = 2
    LF = 3
    DETAIL = 4
    SEGMENT = 5  # v1.1: starts a segment (index, first frame, frame count, flags)
    LAYER = 6  # v1.2: one quality layer of a segment (level byte = layer index)


class LayerKind(IntEnum):
    """What a v1.2 LAYER chunk carries (docs/format.md 11.3)."""

    BAND = 0  # one subband's band payload (docs/format.md 6, without the basis sections)
    BASIS = 1  # trajectory-basis bit planes, new fields and their coefficients (11.5)


class Scheme(IntEnum):
    """Temporal lifting scheme `[predict taps, update taps]`."""

    S20 = 1  # [2,0]
    S22 = 2  # [2,2]
    S42 = 3  # [4,2]
    S62 = 4  # [6,2]


SCHEME_NAMES: dict[Scheme, str] = {
    Scheme.S20: "2,0",
    Scheme.S22: "2,2",
    Scheme.S42: "4,2",
    Scheme.S62: "6,2",
}


class SpatialMode(IntEnum):
    """How quantized coefficients are predicted across the mesh before entropy coding."""

    NONE = 0  # i.i.d. subband samples, as in the seed paper
    PARALLELOGRAM = 1  # wavefront traversal, parallelogram / neighbour-mean prediction


class TemporalMode(IntEnum):
    """How an LF frame is predicted from the previous LF frame."""

    NONE = 0
    PREVIOUS = 1  # residual against the previous LF frame (after spatial prediction)


class ConnectivityMethod(IntEnum):
    """Connectivity chunk coding method."""

    RAW = 0  # face sizes and indices as plain little-endian integers
    ADJACENCY = 1  # adjacency-predicted, entropy-coded (codec/connectivity.py)
    TRAVERSAL = 2  # v1.2: canonical gate traversal (codec/connectivity_traversal.py)
    LABELLED = 3  # v1.3: TRAVERSAL + the input vertex labels (codec/connectivity_labels.py)


HEADER_FLAG_BASIS = 0x01
"""HEADER flags bit (v1.0 only; 0 in v1.1): the stream carries a trajectory basis."""

SEGMENT_FLAG_BASIS = 0x01
"""SEGMENT flags bit (v1.1): this segment carries a trajectory basis (codec/basis.py)."""


class Predictor(IntEnum):
    """Spatial predictor of a band or of a basis field column (docs/format.md 6.4)."""

    PARALLELOGRAM = 0  # multi-parallelogram, neighbour mean where there is none
    BLEND = 1  # mean of PARALLELOGRAM and MEAN
    MEAN = 2  # mean of all earlier neighbours


class BandMode(IntEnum):
    """How a subband's coefficients are represented before quantization."""

    FRAMES = 0  # the subband's frames themselves
    BASIS = 1  # a temporal KLT: float32 basis (n x K) times K quantized spatial fields
