"""Render an episode MCAP's two camera views side by side into a GIF or MP4."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from sim_client.recording.mcap_log import CAMERA_TOPICS, DEFAULT_CONTROL_PERIOD_NS, MessageDecoder, decode_image


class VideoError(ValueError):
    """One-line reason the video could not be made."""


def mp4_writer_available() -> bool:
    return (importlib.util.find_spec("imageio_ffmpeg") is not None
            or importlib.util.find_spec("av") is not None)


def read_frames(path: str | Path) -> list[np.ndarray]:
    """Side-by-side frames (H, 2W, 3), one per step present on both camera topics.
    Reads sequentially, so a truncated file gives the frames up to its last chunk."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    images: dict[str, dict[int, np.ndarray]] = {t: {} for t in CAMERA_TOPICS}
    decode = MessageDecoder()
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    if channel is not None and channel.topic in images:
                        msg = decode(schemas.get(channel.schema_id), channel, record.data)
                        images[channel.topic][record.log_time] = decode_image(msg)
        except EndOfFile:
            pass  # killed writer: keep what was complete
        except (McapError, ValueError) as e:
            raise VideoError(f"cannot read {path}: {e}") from None
    left, right = (images[t] for t in CAMERA_TOPICS)
    times = sorted(set(left) & set(right))
    return [np.concatenate([left[t], right[t]], axis=1) for t in times]


def write_video(mcap_path: str | Path, out: str | Path, fps: float | None = None,
                scale: int = 2) -> int:
    """Write the episode to `out` (.gif or .mp4); returns the number of frames."""
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise VideoError(f"--out must end in .gif or .mp4, not {out.name!r}")
    if suffix == ".mp4" and not mp4_writer_available():
        raise VideoError("mp4 output needs imageio-ffmpeg or PyAV (pip install imageio-ffmpeg); "
                         "use --out NAME.gif instead")
    frames = read_frames(mcap_path)
    if not frames:
        raise VideoError(f"{mcap_path} has no steps with both camera images")
    if scale > 1:
        frames = [np.kron(f, np.ones((scale, scale, 1), dtype=np.uint8)) for f in frames]
    fps = fps or 1e9 / DEFAULT_CONTROL_PERIOD_NS
    out.parent.mkdir(parents=True, exist_ok=True)
    import imageio.v3 as iio

    if suffix == ".gif":
        iio.imwrite(out, np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)
    elif importlib.util.find_spec("av") is not None:
        iio.imwrite(out, np.stack(frames), plugin="pyav", codec="libx264", fps=fps)
    else:
        import imageio.v2 as iio2

        with iio2.get_writer(out, fps=fps, codec="libx264", macro_block_size=16) as w:
            for frame in frames:
                w.append_data(frame)
    return len(frames)
