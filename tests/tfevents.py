"""Reading TensorBoard event files back in tests: a TFRecord reader (u64 length, u32 crc,
payload, u32 crc) and tensorboardX's Event proto. No TensorFlow."""

import struct
from pathlib import Path


def read_events(path):
    """The Event protos of one event file, in order."""
    from tensorboardX.proto import event_pb2

    data = Path(path).read_bytes()
    i, out = 0, []
    while i < len(data):
        (n,) = struct.unpack("<Q", data[i:i + 8])
        payload = data[i + 12:i + 12 + n]  # skip the length's crc
        i += 12 + n + 4  # and the payload's
        ev = event_pb2.Event()
        ev.ParseFromString(payload)
        out.append(ev)
    return out


def event_files(workdir):
    return sorted(Path(workdir).glob("events.out.tfevents.*"))


def read_scalars(workdir) -> dict[str, dict[int, float]]:
    """{tag: {step: value}} of every event file in workdir (later files win)."""
    out: dict[str, dict[int, float]] = {}
    for f in event_files(workdir):
        for ev in read_events(f):
            for v in ev.summary.value:
                out.setdefault(v.tag, {})[ev.step] = v.simple_value
    return out
