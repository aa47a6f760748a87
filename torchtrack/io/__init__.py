"""Session archives and results (docs/session-format.md): reading, validation and atomic writing."""

from torchtrack.io.frames import FrameError, VideoReader, read_mask_png, read_png, write_png, write_video
from torchtrack.io.results import (
    GroundTruth,
    JointTable,
    LinkTable,
    finite_differences,
    read_joints_csv,
    read_links_csv,
    write_joints_csv,
    write_links_csv,
    write_results,
)
from torchtrack.io.session import Session, describe_session, open_session
from torchtrack.io.session_writer import SessionWriter

__all__ = [
    "FrameError",
    "GroundTruth",
    "JointTable",
    "LinkTable",
    "Session",
    "SessionWriter",
    "VideoReader",
    "describe_session",
    "finite_differences",
    "open_session",
    "read_joints_csv",
    "read_links_csv",
    "read_mask_png",
    "read_png",
    "write_joints_csv",
    "write_links_csv",
    "write_png",
    "write_results",
    "write_video",
]
