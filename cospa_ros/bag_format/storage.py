"""The one place where a bag's bytes are read: metadata.yaml and its MCAP files.

`read_storage` turns a bag directory into its undecoded messages per topic, or reports to the
bag's Problems what stops it, naming the bag, the file and, where known, the topic and the
time (called without Problems, it raises them as a BagError). Whatever goes wrong while
parsing damaged bytes (a bad zstd frame, a CRC mismatch, invalid UTF-8, a record that points
past its end, a message on an unknown channel), and whatever exception the parser raises for
it, it is a problem of that bag, so `--skip-bad` can leave the bag out. The metadata.yaml is
checked against the storage (version, files, topics, types, counts) rather than taken on
trust. MCAP records: https://mcap.dev/spec.
"""
from __future__ import annotations

import re
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import lz4.frame
import numpy as np
import yaml
import zstandard

from cospa_ros.bag_format.checks import SALVAGE_HINT, Problems, format_time, strict
from cospa_ros.bag_format.writer import MCAP_MAGIC

RECORD_HINT = 'record with the cospa logger or write_deployments (see docs/bag-format.md)'
NOTHING_TO_SALVAGE = ('no complete chunk comes before the damage, so salvage would keep '
                      'nothing: restore the bag from a copy, or leave it out (--skip-bad)')
METADATA_HINT = ('restore metadata.yaml from a copy, or move it out of the bag and read the bag '
                 'with --salvage (its episode events carry what salvage needs)')
ROSBAG2_VERSIONS = range(1, 10)          # the metadata versions rosbag2 (and rosbags) know
MAX_CHUNK_BYTES = 256 * 2**20            # a larger uncompressed size is damage, not data

_U16, _U32, _U64 = struct.Struct('<H'), struct.Struct('<I'), struct.Struct('<Q')
_MESSAGE = struct.Struct('<HIQQ')        # channel, sequence, log time, publish time
_CHUNK = struct.Struct('<QQQI')          # start, end, uncompressed size, uncompressed CRC
_YAML_LOADER = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)
_ZSTD = zstandard.ZstdDecompressor()


class _DamageError(Exception):
    """A record that cannot be what the MCAP spec says it is."""


@dataclass
class RawBag:
    """The undecoded messages of one bag, by topic, in receive-time order."""

    types: dict[str, str]
    times: dict[str, np.ndarray]
    # Per topic, each message's MCAP publish time: its DDS source timestamp from format 4 (as
    # `ros2 bag record` writes it), else its log time.
    published: dict[str, np.ndarray]
    raws: dict[str, list[bytes]]
    metadata: dict[str, str] | None  # custom_data; None when metadata.yaml is missing
    files: list[str]                 # the .mcap files read, in order
    origin: dict[str, np.ndarray]    # per topic, the index in `files` of each message
    salvage_note: str | None = None  # what a salvaged read holds instead of the whole bag

    def file_of(self, topic: str, index: int) -> str:
        """The file that holds message `index` of `topic`."""
        return self.files[int(self.origin[topic][index])]


@dataclass
class _Mcap:
    """What one MCAP file holds, walked in file order."""

    channels: dict[int, tuple[str, int]] = field(default_factory=dict)  # id -> topic, schema
    schemas: dict[int, str] = field(default_factory=dict)               # id -> type name
    # id -> the log times, publish times and bytes of its messages
    messages: dict[int, tuple[list[int], list[int], list[bytes]]] = field(default_factory=dict)
    cut: str | None = None        # why it stopped early; None when read to its footer
    # Where it stopped: the first time of the chunk it stopped in, or the last time of the
    # complete chunk before the record it stopped at; None when no chunk header was read.
    cut_ns: int | None = None


def _string(buf: bytes, pos: int, end: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    if pos + 4 + n > end:
        raise _DamageError(f'a string of {n} bytes overruns its record')
    return bytes(buf[pos + 4:pos + 4 + n]).decode(), pos + 4 + n


def _walk(buf: bytes, pos: int, end: int, mcap: _Mcap) -> None:
    """Collect the schema, channel and message records of buf[pos:end]."""
    while pos < end:
        if pos + 9 > end:
            raise _DamageError('a record header overruns its chunk')
        op, (length,) = buf[pos], _U64.unpack_from(buf, pos + 1)
        body, pos = pos + 9, pos + 9 + length
        if pos > end:
            raise _DamageError(f'a record of {length} bytes overruns its chunk by {pos - end}')
        if op == 0x05:
            channel, _, t, published_ns = _MESSAGE.unpack_from(buf, body)
            if channel not in mcap.channels:
                raise _DamageError(f'a message on channel {channel}, which no channel '
                                   'record defines')
            times, published, raws = mcap.messages[channel]
            times.append(t)
            published.append(published_ns or t)  # 0: the writer left it out
            raws.append(buf[body + 22:pos])
        elif op == 0x03:
            (schema,) = _U16.unpack_from(buf, body)
            name = _string(buf, body + 2, pos)[0]
            if mcap.schemas.setdefault(schema, name) != name:
                raise _DamageError(f'schema {schema} is defined twice, as {mcap.schemas[schema]} '
                              f'and {name}')
        elif op == 0x04:
            channel, schema = struct.unpack_from('<HH', buf, body)
            topic = _string(buf, body + 4, pos)[0]
            if schema not in mcap.schemas:
                raise _DamageError(f'channel {channel} ({topic}) uses schema {schema}, which no '
                              'schema record defines')
            if mcap.channels.setdefault(channel, (topic, schema)) != (topic, schema):
                raise _DamageError(f'channel {channel} is defined twice, as '
                              f'{mcap.channels[channel][0]} and {topic}')
            mcap.messages.setdefault(channel, ([], [], []))
        else:
            raise _DamageError(f'record opcode {op:#x} where a chunk holds only schemas, channels '
                          'and messages')


def _chunk_records(data: bytes, body: int, end: int) -> bytes:
    """The uncompressed records of the chunk record data[body:end]."""
    _, _, size, crc = _CHUNK.unpack_from(data, body)
    compression, at = _string(data, body + _CHUNK.size, end)
    (n,) = _U64.unpack_from(data, at)
    if at + 8 + n != end:
        raise _DamageError(f'the chunk says {n} compressed bytes; its record holds {end - at - 8}')
    if size > MAX_CHUNK_BYTES:
        raise _DamageError(f'the chunk claims {size} uncompressed bytes')
    payload = data[at + 8:end]
    if compression == 'zstd':
        records = _ZSTD.decompress(payload, max_output_size=size)
    elif compression == 'lz4':
        records = lz4.frame.decompress(payload)
    elif compression == '':
        records = payload
    else:
        raise _DamageError(f'unknown chunk compression {compression!r} (mcap knows zstd and lz4)')
    if len(records) != size:
        raise _DamageError(f'the chunk decompresses to {len(records)} bytes, not {size}')
    if crc and zlib.crc32(records) != crc:
        raise _DamageError('the chunk fails its CRC: its bytes changed after it was written')
    return records


def _read_mcap(path: Path) -> _Mcap:
    """Walk an MCAP file in file order; stop at the first record that is cut or damaged."""
    mcap = _Mcap()
    data = path.read_bytes()
    if not data.startswith(MCAP_MAGIC):
        mcap.cut = f'{path.name} is not an mcap file (bad magic)'
        return mcap
    pos = len(MCAP_MAGIC)
    while True:
        if pos + 9 > len(data):
            mcap.cut = f'{path.name} ends at byte {len(data)} without its footer'
            return mcap
        op, (length,) = data[pos], _U64.unpack_from(data, pos + 1)
        body, end = pos + 9, pos + 9 + length
        if op == 0x06 and body + _CHUNK.size <= len(data):  # where a damage here begins
            mcap.cut_ns = _CHUNK.unpack_from(data, body)[0]
        if end > len(data):
            mcap.cut = f'{path.name} is cut off inside a record at byte {pos} of {len(data)}'
            return mcap
        try:
            if op == 0x06:
                records = _chunk_records(data, body, end)
                _walk(records, 0, len(records), mcap)
                mcap.cut_ns = _CHUNK.unpack_from(data, body)[1]  # what follows is after it
            elif op in (0x03, 0x04, 0x05):
                _walk(data, pos, end, mcap)
            elif op == 0x02:
                if end + len(MCAP_MAGIC) != len(data) or not data.endswith(MCAP_MAGIC):
                    raise _DamageError('the footer is not followed by the end magic')
                mcap.cut_ns = None
                return mcap
        except Exception as error:  # noqa: BLE001 - any parse failure is damage to this file
            mcap.cut = f'{path.name}: damaged record (opcode {op:#x}) at byte {pos}: {error}'
            return mcap
        pos = end


@dataclass
class _Metadata:
    custom: dict[str, str]
    files: list[str]
    topics: dict[str, tuple[str, int]]   # name -> (type, message count)
    total: int


def _read_metadata(bag: Path, problems: Problems) -> _Metadata | None:
    """metadata.yaml, checked for what this reader relies on; None when it cannot be relied on."""
    try:
        document = yaml.load((bag / 'metadata.yaml').read_text(), _YAML_LOADER)
    except Exception as error:  # noqa: BLE001 - bytes of any kind: a broken file, not a bug
        return problems.add(None, None, f'metadata.yaml is not YAML: {type(error).__name__}: '
                            f'{error}', METADATA_HINT)
    if not isinstance(document, dict) or 'rosbag2_bagfile_information' not in document:
        return problems.add(None, None, 'metadata.yaml is empty' if document is None else
                            'metadata.yaml has no rosbag2_bagfile_information', METADATA_HINT)
    try:
        info = document['rosbag2_bagfile_information']
        version, storage = info['version'], info['storage_identifier']
        mode = info.get('compression_mode') or 'none'
        custom = {str(k): str(v) for k, v in (info.get('custom_data') or {}).items()}
        files = [str(x) for x in info['relative_file_paths']]
        topics: dict[str, tuple[str, int]] = {}
        for entry in info['topics_with_message_count']:  # one entry per connection
            meta = entry['topic_metadata']
            name, msgtype = str(meta['name']), str(meta['type'])
            _, count = topics.get(name, (msgtype, 0))
            topics[name] = (msgtype if name not in topics or topics[name][0] == msgtype
                            else f'{topics[name][0]} and {msgtype}',
                            count + int(entry['message_count']))
        total = int(info['message_count'])
    except Exception as error:  # noqa: BLE001 - YAML of any shape: a broken file, not a bug
        return problems.add(None, None, f'metadata.yaml is unreadable: '
                            f'{type(error).__name__}: {error}', RECORD_HINT)
    if type(version) is not int or version not in ROSBAG2_VERSIONS:
        return problems.add(None, None, f'metadata.yaml has version {version!r}; rosbag2 '
                            f'writes versions {ROSBAG2_VERSIONS[0]} to {ROSBAG2_VERSIONS[-1]}',
                            RECORD_HINT)
    if storage != 'mcap' or str(mode).lower() not in ('none', ''):
        return problems.add(None, None, f'storage {storage!r} with compression mode {mode!r}; '
                            'cospa bags are mcap with zstd chunks', 'convert with '
                            'rosbags-convert or re-record with --storage mcap '
                            '--storage-preset-profile zstd_small')
    bad = [f for f in files if not f or Path(f).name != f or not (bag / f).is_file()]
    if bad or not files:
        return problems.add(None, None, f'metadata.yaml lists bag files {files}, of which {bad} '
                            'are not files of this bag directory', 'copy the whole bag '
                            'directory; relative_file_paths name the .mcap files beside '
                            'metadata.yaml')
    unlisted = sorted({p.name for p in bag.glob('*.mcap')} - set(files))
    if unlisted:
        return problems.add(None, None, f'{unlisted} are in the bag directory but not in '
                            'metadata.yaml', 'remove the stray files, or restore the '
                            'metadata.yaml that lists them')
    return _Metadata(custom, files, topics, total)


def _natural(path: Path) -> tuple:
    """deployment_2.mcap before deployment_10.mcap, as rosbag2 numbers its split files."""
    return tuple(int(p) if p.isdigit() else p for p in re.split(r'(\d+)', path.name))


def read_storage(bag: Path, salvage: bool, problems: Problems | None = None) -> RawBag | None:
    """Every message of `bag`; with `salvage`, a cut or damaged bag up to its first damage.

    What stops the read is reported to `problems`, and None returned; without `problems`, it is
    raised as a BagError (`strict`)."""
    if problems is None:
        problems = Problems(bag)
        raw = read_storage(bag, salvage, problems)
        strict(problems)
        return raw
    if (bag / 'metadata.yaml').exists():
        meta = _read_metadata(bag, problems)
        if meta is None:
            return None
        files, custom = meta.files, meta.custom
    elif not any(bag.glob('*.mcap')):
        return problems.add(None, None, 'not a bag directory: no metadata.yaml and no .mcap '
                            'file', 'an archive is a directory of deployment bag directories; '
                            'remove anything else')
    elif not salvage:
        return problems.add(None, None, 'metadata.yaml is missing (the recorder was killed '
                            'before it closed the bag?)', SALVAGE_HINT)
    else:
        meta, custom = None, None
        files = [p.name for p in sorted(bag.glob('*.mcap'), key=_natural)]
    types: dict[str, str] = {}
    per_topic: dict[str, list[tuple[list[int], list[int], list[bytes], int]]] = {}
    cut, unread = None, []
    for i, name in enumerate(files):
        try:
            mcap = _read_mcap(bag / name)
        except OSError as error:
            return problems.add(None, None, f'{name} cannot be read: {error}', 'check the disk '
                                'and the file permissions')
        for channel, (topic, schema) in mcap.channels.items():
            msgtype = mcap.schemas[schema]
            if types.setdefault(topic, msgtype) != msgtype:
                return problems.add(topic, None, f'{name}: topic {topic} is recorded as both '
                                    f'{types[topic]} and {msgtype}', 'record one type per '
                                    f'topic; {RECORD_HINT}')
            per_topic.setdefault(topic, []).append((*mcap.messages[channel], i))
        if mcap.cut is not None:
            if not salvage:
                kept = any(len(ts) for parts in per_topic.values() for ts, *_ in parts)
                return problems.add(None, mcap.cut_ns, f'cut off mid-write or corrupt: '
                                    f'{mcap.cut}', SALVAGE_HINT if kept else NOTHING_TO_SALVAGE)
            cut, unread, files = mcap.cut, files[i + 1:], files[:i + 1]
            break  # salvage keeps what precedes the first damage, never data past a hole
    times, published, raws, origin = _group(per_topic)
    if cut is not None and not any(len(t) for t in times.values()):
        return problems.add(None, None, f'no complete messages to salvage: {cut}',
                            NOTHING_TO_SALVAGE)
    if meta is not None and cut is None and not _agrees_with_metadata(problems, meta, types,
                                                                      times):
        return None
    return RawBag(types, times, published, raws, custom, files, origin,
                  _salvage_note(meta is None, cut, unread, times))


def _salvage_note(no_metadata: bool, cut: str | None, unread: list[str],
                  times: dict[str, np.ndarray]) -> str | None:
    """What a salvaged read holds instead of the whole bag, for the user to weigh; None for a
    whole bag."""
    notes = ['no metadata.yaml: the identity is read from the episode events'] if no_metadata \
        else []
    if cut is not None:
        last = max(int(t[-1]) for t in times.values() if len(t))
        notes.append(f'{cut}: read up to bag time {format_time(last)}'
                     + (f', {", ".join(unread)} not read' if unread else ''))
    return '; '.join(notes) or None


def _group(per_topic: dict[str, list[tuple[list[int], list[int], list[bytes], int]]]
           ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict[str, list[bytes]],
                      dict[str, np.ndarray]]:
    """Merge the messages of each topic across channels and files, sorted by receive time:
    their log times, publish times, bytes and file indices."""
    times, published, raws, origin = {}, {}, {}, {}
    for topic, parts in per_topic.items():
        t = np.concatenate([np.asarray(ts, np.int64) for ts, _, _, _ in parts])
        p = np.concatenate([np.asarray(ps, np.int64) for _, ps, _, _ in parts])
        r = [raw for _, _, rs, _ in parts for raw in rs]
        o = np.concatenate([np.full(len(ts), i, np.int16) for ts, _, _, i in parts])
        if (np.diff(t) < 0).any():
            order = np.argsort(t, kind='stable')
            t, p, o, r = t[order], p[order], o[order], [r[i] for i in order]
        times[topic], published[topic], raws[topic], origin[topic] = t, p, r, o
    return times, published, raws, origin


def _agrees_with_metadata(problems: Problems, meta: _Metadata, types: dict[str, str],
                          times: dict[str, np.ndarray]) -> bool:
    """metadata.yaml must describe the storage: the same topics, types and counts."""
    found = len(problems)
    for topic in sorted(set(meta.topics) | set(types)):
        listed, stored = meta.topics.get(topic), types.get(topic)
        count = len(times.get(topic, ()))
        if listed is None or stored is None:
            where = 'metadata.yaml' if listed is None else 'the storage'
            problems.add(topic, None, f'topic {topic} is missing from {where}', 'metadata.yaml '
                         'and the .mcap files disagree; restore the bag from a copy, or move '
                         'metadata.yaml out of the bag and read it with --salvage')
        elif listed != (stored, count):
            problems.add(topic, None, f'metadata.yaml says {listed[1]} messages of {listed[0]}; '
                         f'the storage holds {count} of {stored}', 'restore the bag from a '
                         'copy, or move metadata.yaml out of the bag and read it with '
                         '--salvage')
    stored_total = sum(len(t) for t in times.values())
    if len(problems) == found and meta.total != stored_total:
        problems.add(None, None, f'metadata.yaml says {meta.total} messages; the storage holds '
                     f'{stored_total}', 'restore the bag from a copy')
    return len(problems) == found
