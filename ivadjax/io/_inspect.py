"""A printable table of a recording's topics (``ivadjax inspect``)."""

from __future__ import annotations

from pathlib import Path

from ivadjax.io._mcap_scan import bag_metadata_counts, mcap_topics

__all__ = ["topics_table"]


def topics_table(path) -> str:
    """Topic, schema, encoding and count per topic of an ``.mcap`` file or rosbag2 folder.

    For a rosbag2 folder with a ``metadata.yaml`` two more columns give the count it
    states and whether the two agree.
    """
    topics = mcap_topics(path)
    meta = bag_metadata_counts(path) if Path(path).is_dir() else None
    head = ["topic", "schema", "encoding", "count"]
    rows = [[t, i.schema_name or "-", i.message_encoding, str(i.message_count)]
            for t, i in topics.items()]
    if meta is not None:
        head += ["metadata.yaml", "agree"]
        for r in rows:
            m = meta.get(r[0])
            r += ["-" if m is None else str(m), "yes" if m == int(r[3]) else "NO"]
        rows += [[t, "-", "-", "0", str(m), "yes" if m == 0 else "NO"]
                 for t, m in meta.items() if t not in topics]
    widths = [max(len(x) for x in col) for col in zip(head, *rows)]
    fmt = lambda r: "  ".join(x.ljust(w) for x, w in zip(r, widths)).rstrip()  # noqa: E731
    lines = [fmt(head), fmt(["-" * w for w in widths]), *map(fmt, rows)]
    total = sum(i.message_count for i in topics.values())
    lines.append(f"{len(topics)} topic(s), {total} message(s)")
    return "\n".join(lines)
