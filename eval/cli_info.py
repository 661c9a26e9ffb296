"""``saa info RECORDING``: what a recording holds, stream by stream; ``saa config show``: the configuration a command
would use."""

from __future__ import annotations

from pathlib import Path

import typer


def info(
    recording: Path = typer.Argument(
        ..., help="A bag, ROS 2 bag folder, KITTI folder, .pcap, VectorNav file or MAVLink telemetry log (.tlog)."
    ),
    topic: list[str] = typer.Option(None, "--topic", help="Read only these topics (repeatable)."),
    count: bool = typer.Option(True, "--count/--no-count", help="Read every record to count and check stamps."),
) -> None:
    """List the streams of a recording, count records per kind and report skipped (damaged) messages."""
    from collections import Counter

    from rich.console import Console
    from rich.table import Table

    from hw import open_recording, record_kind
    from hw.rosbag import RosbagRecording

    console = Console()
    if recording.suffix.lower() == ".tlog":
        _tlog_info(console, recording, topic)
        return
    with open_recording(recording, topics=topic or None) as rec:
        table = Table(title=str(recording))
        for col in ("stream", "kind", "type", "messages"):
            table.add_column(col)
        for s in rec.streams():
            table.add_row(s.name, s.kind, s.msgtype, "" if s.count is None else str(s.count))
        bag = isinstance(rec, RosbagRecording)
        if bag and not topic:  # a topic that is not read is listed too, with the reason, rather than left out
            for s, why in rec.unread_topics():
                table.add_row(s.name, s.kind or "-", s.msgtype, f"{s.count} (not read: {why})")
        console.print(table)
        for note in rec.notes if bag else ():
            console.print(f"note: {note}")
        if not count:
            return
        kinds: Counter[str] = Counter()
        first = last = None
        for r in rec:
            kinds[record_kind(r)] += 1
            first = r.t_ns if first is None else first
            last = r.t_ns
        span = 0.0 if first is None else (last - first) / 1e9
        console.print(", ".join(f"{k}: {n}" for k, n in sorted(kinds.items())) or "no records", f"over {span:.3f} s")
        console.print(f"skipped: {rec.skipped.summary()}")
        # what the damage was, where the reader kept it (a bag's last skipped message, VectorNav's first problems)
        example = getattr(rec, "last_error", None) or next(iter(getattr(rec, "errors", None) or ()), None)
        if rec.skipped and example:
            console.print(f"  e.g. {example}")


def _tlog_info(console, path: Path, types: list[str] | None) -> None:
    """A telemetry log's messages by source (system/component) and type, its span and what was skipped."""
    from collections import Counter

    from rich.table import Table

    from hw.mavlink import read_tlog
    from hw.recording import SkipCounter

    skipped = SkipCounter()
    counts: Counter[tuple[int, int, str]] = Counter()
    first = last = None
    for m in read_tlog(path, types=list(types) if types else None, skipped=skipped):
        counts[(*m.src, m.type)] += 1
        first = m.t_ns if first is None else first
        last = m.t_ns
    table = Table(title=str(path))
    for col in ("source (system/component)", "message", "messages"):
        table.add_column(col)
    for (sysid, compid, kind), n in sorted(counts.items()):
        table.add_row(f"{sysid}/{compid}", kind, str(n))
    console.print(table)
    span = 0.0 if first is None else (last - first) / 1e9
    console.print(f"{sum(counts.values())} MAVLink messages over {span:.3f} s (logger time)")
    console.print(f"skipped: {skipped.summary()}")


config_app = typer.Typer(name="config", help="The configuration tree (rig, nav, perception, tracker, guidance, live).",
                         no_args_is_help=True)


@config_app.command("show")
def config_show(
    config: Path = typer.Option(None, "--config", help="Root config YAML (default: the thesis rig's defaults)."),
    section: str = typer.Option(None, "--section", help="Only this top-level section, e.g. live or nav."),
) -> None:
    """Print the full configuration a --config file gives (every default spelled out), as YAML: the same file
    drives eval-traj, saa-eval and live."""
    from eval.config import load_config

    typer.echo(load_config(config).to_yaml(section), nl=False)


def register(app: typer.Typer) -> None:
    app.command("info")(info)
    app.add_typer(config_app)
