"""The blob key layout: the one place that says where an animation's blobs live.

Every blob of an animation is under `animation_prefix(id)`, so deleting an animation is one
`BlobStore.delete_prefix` and the ids with blobs are `BlobStore.children(ROOT)`:

    animations/<id>/upload/<file name>          an uploaded frame file (role "frame")
    animations/<id>/upload/mesh/<file name>     the mesh of a point cache (role "mesh")
    animations/<id>/stream.mwv                  the encoded stream (appears when the job is done)
    animations/<id>/tasks/head.bin              a split job's stream head (until it is assembled)
    animations/<id>/tasks/segment-<s>.bin       a split job's segment s chunks (the same)
    animations/<id>/decoded/L<k>[-full]<ext>    a server-side decode, cached
"""

from __future__ import annotations

ROOT = "animations"
"""The prefix under which every animation's blobs live."""


def animation_prefix(anim_id: str) -> str:
    """Everything stored for `anim_id` (delete this prefix to remove the animation's blobs)."""
    return f"{ROOT}/{anim_id}"


def upload_prefix(anim_id: str) -> str:
    """The uploaded input files of `anim_id` (removed once its job has finished)."""
    return f"{animation_prefix(anim_id)}/upload"


def input_key(anim_id: str, role: str, filename: str) -> str:
    """The key of an uploaded file: frames keep their names (the OBJ reader orders them by
    name), the mesh of a point cache goes to its own folder so that names cannot collide.
    `filename` must already be a safe base name (`service.uploads.safe_filename`)."""
    if role not in ("frame", "mesh"):
        raise ValueError(f"unknown input role {role!r}")
    sub = "" if role == "frame" else "mesh/"
    return f"{upload_prefix(anim_id)}/{sub}{filename}"


def stream_key(anim_id: str) -> str:
    """The encoded `.mwv` stream of `anim_id`."""
    return f"{animation_prefix(anim_id)}/stream.mwv"


def tasks_prefix(anim_id: str) -> str:
    """The parts of a job split into segment tasks (removed once it is assembled or failed)."""
    return f"{animation_prefix(anim_id)}/tasks"


def head_key(anim_id: str) -> str:
    """A split job's stream head (file header, HEADER, CONNECTIVITY)."""
    return f"{tasks_prefix(anim_id)}/head.bin"


def segment_key(anim_id: str, index: int) -> str:
    """A split job's segment `index`: its SEGMENT chunk and the chunks that follow it."""
    if index < 0:
        raise ValueError(f"segment index must be >= 0, got {index}")
    return f"{tasks_prefix(anim_id)}/segment-{int(index):06d}.bin"


def decoded_key(anim_id: str, level: int, full_rate: bool, ext: str) -> str:
    """A server-side decode of `anim_id` at detail level `level` (`ext` with its dot)."""
    return f"{animation_prefix(anim_id)}/decoded/L{int(level)}{'-full' if full_rate else ''}{ext}"
