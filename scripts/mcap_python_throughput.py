#!/usr/bin/env python3
"""Times the Python `mcap` reader and writer on the shared MCAP files, for the comparison with
chiro's (benches/runtime.rs, group runtime/mcap). Read: iterate every message of the file held
in memory (BytesIO), MB/s of file bytes. Write: the same messages into a zstd-chunked file
(1 MiB chunks, as chiro's LogWriter), closed with fsync as LogWriter::finish does, MB/s of
payload bytes. Best of N runs.

    .venv/bin/python scripts/mcap_python_throughput.py [DATA_DIR] [--runs N]
"""
import io
import os
import sys
import tempfile
import time

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer


def best(fn, runs):
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    runs = int(sys.argv[sys.argv.index("--runs") + 1]) if "--runs" in sys.argv else 5
    args = [a for a in args if a != str(runs)]
    here = os.path.dirname(os.path.abspath(__file__))
    data = args[0] if args else os.environ.get("CHIRO_DATA_DIR", os.path.join(here, "..", "..", "shared", "data"))
    for name in ["uncompressed.mcap", "compressed.mcap", "nav2_turtlebot.mcap"]:
        with open(os.path.join(data, "mcap", name), "rb") as f:
            buf = f.read()

        def read():
            n = 0
            for _schema, _channel, _message in make_reader(io.BytesIO(buf)).iter_messages():
                n += 1
            return n

        msgs = list(make_reader(io.BytesIO(buf)).iter_messages())
        payload = sum(len(m.data) for _, _, m in msgs)

        def write():
            out = tempfile.NamedTemporaryFile(suffix=".mcap")
            w = Writer(out, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
            w.start(profile="ros2", library="bench")
            schemas, channels = {}, {}
            for s, c, m in msgs:
                if s is not None and s.id not in schemas:
                    schemas[s.id] = w.register_schema(s.name, s.encoding, s.data)
                if c.id not in channels:
                    channels[c.id] = w.register_channel(c.topic, c.message_encoding, schemas.get(c.schema_id, 0))
                w.add_message(channels[c.id], m.log_time, m.data, m.publish_time)
            w.finish()
            out.flush()
            os.fsync(out.fileno())
            out.close()

        tr, tw = best(read, runs), best(write, runs)
        print(f"{name}: {len(buf)} B, {len(msgs)} messages; read {len(buf) / tr / 1e6:.1f} MB/s "
              f"({tr * 1e3:.2f} ms); write zstd {payload / tw / 1e6:.1f} MB/s of {payload} B payload "
              f"({tw * 1e3:.2f} ms)")


if __name__ == "__main__":
    main()
