"""Rebuild a rosbag2 (MCAP) folder that a killed recorder left unfinished.

A recorder that dies without closing its bag (SIGKILL, power loss) leaves ``bag/bag.mcap`` without
summary and footer and no ``metadata.yaml``: no reader opens it. :class:`~blind_planner.run.recording.BagWriter`
writes the schema and channel records first and then one complete chunk at a time, so the file is
a valid MCAP data section up to a possibly torn last record. :func:`repair_bag` reads every complete
record (schemas, channels, chunks, loose messages), stops at the first torn one, and writes a new,
indexed bag with rosbags' writer: same topics, types, offered QoS, log times and bytes, with the
``custom_data`` given (the run's resolved scenario and seeds, :func:`~blind_planner.run.recording.bag_custom_data`).
The original folder is kept beside it as ``<bag>.unrepaired``.

ROS-free (rosbags only); ``blind-planner repair RUN_DIR`` (:func:`repair_run`) calls it.
"""

from __future__ import annotations

import argparse
import shutil
import struct
import sys
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import BinaryIO

from blind_planner.run.recording import BAG_VERSION, bag_custom_data, read_bag_counts
from blind_planner.run.run_state import mark_stale, run_in_progress

MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 0x02, 0x03, 0x04, 0x05, 0x06, 0x0F
#: A record larger than this is taken for garbage (a torn length field), not read.
_MAX_RECORD = 2**34


class RepairError(Exception):
    """The folder holds no MCAP that can be repaired (no file, not MCAP, no header)."""


@dataclass
class McapScan:
    """What the complete records of an MCAP file hold."""

    schemas: dict[int, tuple[str, str, str]] = field(default_factory=dict)           # id -> (name, encoding, data)
    channels: dict[int, tuple[int, str, str, bytes]] = field(default_factory=dict)   # id -> (schema, topic, enc, meta)
    messages: list[tuple[int, int, bytes]] = field(default_factory=list)             # (channel id, log time, data)
    chunks: int = 0
    complete: bool = False       # footer reached: nothing was lost
    bytes_read: int = 0          # where the complete records end
    file_size: int = 0


def _u16(b: bytes, o: int) -> int:
    return struct.unpack_from("<H", b, o)[0]


def _u32(b: bytes, o: int) -> int:
    return struct.unpack_from("<I", b, o)[0]


def _u64(b: bytes, o: int) -> int:
    return struct.unpack_from("<Q", b, o)[0]


def _string(b: bytes, o: int) -> tuple[bytes, int]:
    n = _u32(b, o)
    end = o + 4 + n
    if end > len(b):
        raise ValueError("string runs past its record")
    return b[o + 4:end], end


def _records(bio: BinaryIO):
    """Yield ``(op, body, end offset)`` for each complete record; stop at a torn or absurd one."""
    while True:
        head = bio.read(9)
        if len(head) < 9:
            return
        op, size = head[0], _u64(head, 1)
        if size > _MAX_RECORD:
            return
        body = bio.read(size)
        if len(body) < size:
            return
        yield op, body, bio.tell()


def _take(scan: McapScan, op: int, body: bytes) -> None:
    """Add one schema, channel or message record to ``scan`` (other records are skipped)."""
    if op == _OP_SCHEMA:
        sid = _u16(body, 0)
        name, o = _string(body, 2)
        enc, o = _string(body, o)
        data, _ = _string(body, o)
        scan.schemas[sid] = (name.decode(), enc.decode(), data.decode())
    elif op == _OP_CHANNEL:
        cid, sid = _u16(body, 0), _u16(body, 2)
        topic, o = _string(body, 4)
        enc, o = _string(body, o)
        meta, _ = _string(body, o)
        scan.channels[cid] = (sid, topic.decode(), enc.decode(), meta)
    elif op == _OP_MESSAGE:
        cid, log_time = _u16(body, 0), _u64(body, 6)
        scan.messages.append((cid, log_time, body[22:]))


def _chunk_records(body: bytes) -> list[tuple[int, bytes]]:
    """The records inside one chunk record (decompressed)."""
    from rosbags.rosbag2.storage_mcap import decompress

    uncompressed_size, crc = _u64(body, 16), _u32(body, 24)
    compression, o = _string(body, 28)
    size = _u64(body, o)
    data = body[o + 8:o + 8 + size]
    if len(data) != size:
        raise ValueError("chunk data runs past its record")
    raw = decompress(data, compression.decode(), uncompressed_size, crc)
    out, bio = [], BytesIO(raw)
    for op, inner, _ in _records(bio):
        out.append((op, inner))
    if bio.tell() != len(raw):
        raise ValueError("torn record inside a chunk")
    return out


def scan_mcap(path: str | Path) -> McapScan:
    """Read every complete record of an MCAP file (complete or cut short); RepairError if it is none."""
    path = Path(path)
    scan = McapScan(file_size=path.stat().st_size)
    with open(path, "rb") as bio:
        if bio.read(8) != MCAP_MAGIC:
            raise RepairError(f"{path} is not an MCAP file (or is empty: the recorder died before writing)")
        scan.bytes_read = 8
        for op, body, end in _records(bio):
            if op in (_OP_FOOTER, _OP_DATA_END):   # the data section is whole; the summary repeats it
                scan.complete = True
                scan.bytes_read = scan.file_size
                break
            try:
                if op == _OP_CHUNK:
                    inner = _chunk_records(body)
                    for iop, ibody in inner:
                        _take(scan, iop, ibody)
                    scan.chunks += 1
                else:
                    _take(scan, op, body)
            except (ValueError, struct.error, LookupError) as exc:  # a damaged record: keep what came before
                if op == _OP_CHUNK:
                    break
                raise RepairError(f"{path}: damaged record at offset {end - len(body) - 9}: {exc}") from None
            scan.bytes_read = end
    if not scan.channels:
        raise RepairError(f"{path}: no channel records (the recorder died before it declared its topics)")
    return scan


def bag_problem(bag_dir: str | Path) -> str | None:
    """Why the rosbag2 folder cannot be read (None: it reads)."""
    from rosbags.rosbag2 import Reader

    bag_dir = Path(bag_dir)
    if not bag_dir.is_dir():
        return f"{bag_dir} does not exist"
    if not (bag_dir / "metadata.yaml").exists():
        return "no metadata.yaml (the recorder did not close the bag)"
    try:
        with Reader(bag_dir):
            pass
    except Exception as exc:  # rosbags raises several types for a broken file
        return f"unreadable: {exc}"
    return None


@dataclass
class RepairReport:
    bag: Path
    repaired: bool
    problem: str | None
    counts: dict[str, int]
    lost_bytes: int = 0
    chunks: int = 0
    kept: Path | None = None


def repair_bag(bag_dir: str | Path, custom_data: dict[str, str] | None = None, force: bool = False) -> RepairReport:
    """Rebuild ``bag_dir`` from the complete records of its MCAP file (see the module docstring).

    Nothing is done when the bag reads (unless ``force``). The original folder is renamed to
    ``<name>.unrepaired`` (an older one of that name is replaced).
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.storage_mcap import get_qos
    from rosbags.typesys import Stores, get_typestore

    bag_dir = Path(bag_dir)
    problem = bag_problem(bag_dir)
    if problem is None and not force:
        return RepairReport(bag_dir, False, None, read_bag_counts(bag_dir))
    files = sorted(bag_dir.glob("*.mcap"))
    if len(files) != 1:
        raise RepairError(f"{bag_dir}: expected one .mcap file, found {len(files)}")
    scan = scan_mcap(files[0])

    work = bag_dir.parent / f".{bag_dir.name}.repairing"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    new = work / bag_dir.name   # the writer names its file after the folder: bag/bag.mcap again
    typestore = get_typestore(Stores.ROS2_JAZZY)
    writer = Writer(new, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
    for key, value in (custom_data or {}).items():
        writer.set_custom_data(key, value)
    writer.open()
    conns = {}
    for cid, (sid, topic, enc, meta) in sorted(scan.channels.items()):
        name, _, msgdef = scan.schemas.get(sid, ("", "", ""))
        try:
            rihs01 = typestore.hash_rihs01(name)
        except Exception:  # a type the Jazzy store does not know: keep it, without a hash
            rihs01 = "RIHS01_" + "0" * 64
        conns[cid] = writer.add_connection(topic, name, msgdef=msgdef, rihs01=rihs01, serialization_format=enc,
                                           offered_qos_profiles=get_qos(meta))
    for cid, log_time, data in scan.messages:
        if cid in conns:
            writer.write(conns[cid], log_time, data)
    writer.close()

    kept = bag_dir.with_name(bag_dir.name + ".unrepaired")
    shutil.rmtree(kept, ignore_errors=True)
    bag_dir.rename(kept)
    new.rename(bag_dir)
    shutil.rmtree(work, ignore_errors=True)
    return RepairReport(bag_dir, True, problem, read_bag_counts(bag_dir), scan.file_size - scan.bytes_read,
                        scan.chunks, kept)


def repair_run(run_dir: str | Path) -> tuple[dict | None, RepairReport | None]:
    """``blind-planner repair RUN_DIR``: mark a dead run's run.json stale, rebuild its bag if it needs it.

    Returns (run.json when it was marked stale, the bag report or None without a bag folder).
    Raises RepairError while the run's orchestrator is still alive.
    """
    run_dir = Path(run_dir)
    live = run_in_progress(run_dir)
    if live is not None:
        raise RepairError(f"{run_dir} is in use by a running orchestrator (pid {live.get('pid')})")
    stale = mark_stale(run_dir)
    bag_dir = run_dir / "bag"
    if not bag_dir.exists():
        return stale, None
    return stale, repair_bag(bag_dir, run_custom_data(run_dir))


def run_custom_data(run_dir: str | Path) -> dict[str, str] | None:
    """The custom data a repaired bag gets: the run folder's scenario.resolved.yaml and its seeds."""
    import yaml

    resolved = Path(run_dir) / "scenario.resolved.yaml"
    if not resolved.exists():
        return None
    text = resolved.read_text()
    data = yaml.safe_load(text) or {}
    seeds = {k: (data.get(k) or {}).get("seed") for k in ("gate", "risk", "sim")}
    return bag_custom_data(text, seeds, recording="repaired")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``repair`` to the ``blind-planner`` parser."""
    p = subparsers.add_parser("repair", help="after a killed run: mark run.json stale, rebuild an unfinished bag")
    p.add_argument("run_dir", metavar="RUN_DIR", help="the run folder (with run.json and bag/)")
    return p


def run(args: argparse.Namespace, out=None) -> int:
    """``blind-planner repair RUN_DIR``: 0 when the folder is consistent afterwards, 1 when it cannot be."""
    out = out if out is not None else sys.stdout
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        print(f"{run_dir}: no such run folder", file=sys.stderr)
        return 2
    try:
        stale, report = repair_run(run_dir)
    except RepairError as exc:
        print(f"cannot repair {run_dir}: {exc}", file=sys.stderr)
        return 1
    if stale is not None:
        print(f"run.json: state {stale['previous_state']} -> stale (orchestrator pid {stale.get('pid')} is gone)",
              file=out)
    if report is None:
        print(f"{run_dir}: no bag folder", file=out)
    elif not report.repaired:
        print(f"{report.bag}: complete, nothing to repair ({sum(report.counts.values())} messages)", file=out)
    else:
        print(f"{report.bag}: rebuilt from {report.chunks} complete chunk(s) ({report.problem}); "
              f"{sum(report.counts.values())} messages kept, {report.lost_bytes} trailing byte(s) dropped; "
              f"the original is in {report.kept}", file=out)
        for topic, n in sorted(report.counts.items()):
            print(f"  {topic}: {n}", file=out)
    return 0
