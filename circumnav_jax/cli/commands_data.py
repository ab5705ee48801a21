"""Commands on recorded data (issue 21):

  circumnav import-flight --ulog [NAME=]A.ulg --ulog [NAME=]B.ulg --uwb capture.bin --out DIR
                          [--experiment NAME] (--tag-map NODE=DRONE ... | --tags tags.yaml)
                          [--uwb-offset SECONDS|auto] [--uwb-clock system|local] [--ignore-node N]
                          [--ulog-offset NAME=SECONDS] [--origin NAME=E,N,U] [--json]
  circumnav log export LOG [--format parquet|csv] [--out PATH] [--json]
  circumnav log info LOG [--json]

``import-flight`` writes the MILUV layout that ``circumnav study real-uwb --data DIR
--experiment NAME`` reads (:mod:`circumnav_jax.datasets.flight_import`: the ULog pose plays
the ground truth, the clocks and the node-to-drone map are explicit); ``log export`` turns an
onboard flight log into one flat table (:mod:`circumnav_jax.datasets.flightlog_export`).
"""

from __future__ import annotations

import json
import math

from circumnav_jax.cli.options import print_json

__all__ = ["add_parsers", "cmd_import_flight", "cmd_log_export", "cmd_log_info"]


def _named(values, what: str, n: int) -> dict:
    """NAME=v1[,v2,...] strings -> {NAME: floats (n of them)}."""
    out = {}
    for v in values or ():
        name, sep, rest = v.partition("=")
        try:
            nums = [float(x) for x in rest.split(",")] if sep and name else None
        except ValueError:
            nums = None
        if nums is None or len(nums) != n or not all(math.isfinite(x) for x in nums):
            form = "NAME=SECONDS" if n == 1 else "NAME=E,N,U"
            raise ValueError(f"{what} {v!r}: expected {form} (finite numbers)")
        out[name] = nums[0] if n == 1 else tuple(nums)
    return out


def cmd_import_flight(args) -> int:
    from circumnav_jax.datasets import flight_import as FI

    offset = args.uwb_offset.strip()
    if offset != "auto":
        try:
            offset = float(offset)
        except ValueError:
            raise ValueError(f"--uwb-offset must be a number of seconds or 'auto', not {args.uwb_offset!r}") from None
    s = FI.import_flight(
        FI.parse_ulog_args(args.ulog), args.uwb, args.out, args.experiment, tag_map=FI.parse_tag_map(args.tag_map),
        tags_file=args.tags, ignore_nodes=args.ignore_node or (), uwb_offset=offset, clock=args.uwb_clock,
        ulog_offsets=_named(args.ulog_offset, "--ulog-offset", 1), origins=_named(args.origin, "--origin", 3))
    if args.json:
        print_json(s)
        return 0
    r, c = s["ranges"], s["clock"]
    where = f"{s['data_dir']}/{s['experiment']}"
    print(f"imported flight -> {where}: drones {', '.join(s['drones'])}; {r['kept']} of {r['read']} ranges kept "
          f"(dropped: {', '.join(f'{k} {v}' for k, v in r['dropped'].items() if v) or 'none'})")
    print("pairs: " + ", ".join(f"{p} {n}" for p, n in s["pairs"].items()))
    line = f"LinkTrack {c['uwb_clock']} clock + {c['uwb_offset_s']:.3f} s ({c['uwb_offset_source']}"
    if c["alignment"]:
        line += f", median |range - estimate| {c['alignment']['median_abs_residual_m']:.3f} m"
    print(line + f"); range - estimate: median |.| {r['median_abs_range_minus_estimate_m']:.3f} m")
    print(f"ground truth here is PX4's pose estimate, not motion capture (see {where}/PROVENANCE.md)")
    print(f"next: circumnav study real-uwb --data {s['data_dir']} --experiment {s['experiment']}")
    return 0


def cmd_log_export(args) -> int:
    from circumnav_jax.datasets.flightlog_export import export_log

    s = export_log(args.log, args.out, args.format)
    if args.json:
        print_json(s)
    else:
        rd = s["read"]
        damage = (f"; {rd['corrupt_records']} corrupt records, {rd['skipped_bytes']} bytes skipped"
                  if rd["corrupt_records"] or rd["skipped_bytes"] else "") + ("; log truncated" if rd["truncated"] else "")
        print(f"{s['out']}: {s['rows']} rows x {s['columns']} columns ({s['format']}; "
              + ", ".join(f"{k} {v}" for k, v in s["kinds"].items()) + damage + ")")
    return 0


def cmd_log_info(args) -> int:
    from circumnav_jax.datasets.flightlog_export import log_info

    s = log_info(args.log)
    if args.json:
        print_json(s)
        return 0
    rd = s["read"]
    print(f"{s['log']}: {rd['records']} records, {rd['corrupt_records']} corrupt, {rd['skipped_bytes']} bytes skipped"
          + (", truncated" if rd["truncated"] else ""))
    print("header: " + json.dumps(s["header"], default=str))
    for kind, d in s["kinds"].items():
        span = f", t {d['t'][0]:.3f}..{d['t'][1]:.3f}" if d["t"] else ""
        arrays = ", ".join(f"{n} {dt}{tuple(sh)}" for n, (dt, sh) in d["arrays"].items())
        print(f"  {kind}: {d['records']} records{span}" + (f"; arrays {arrays}" if arrays else ""))
    return 0


def add_parsers(sub) -> None:
    """Register this module's subcommands on the ``circumnav`` subparsers ``sub``."""
    im = sub.add_parser("import-flight", help="PX4 ULogs and a LinkTrack capture into the MILUV layout (real-uwb study)",
                        description="Convert one PX4 ULog per drone and one LinkTrack UWB capture into a folder in "
                                    "the MILUV layout for `circumnav study real-uwb --data DIR --experiment NAME`. "
                                    "The ULog pose (PX4's estimate) plays the ground truth.")
    im.add_argument("--ulog", action="append", required=True, metavar="[NAME=]PATH",
                    help="a drone's PX4 ULog (repeat per drone; the drone is named by NAME or the file's stem)")
    im.add_argument("--uwb", required=True, metavar="CAPTURE", help="the LinkTrack byte capture (NodeFrame2/NodeFrame3)")
    im.add_argument("--out", required=True, metavar="DIR", help="the data folder to write (MILUV layout)")
    im.add_argument("--experiment", default="flight", metavar="NAME", help="the experiment folder inside DIR (default flight)")
    im.add_argument("--tag-map", action="append", default=None, metavar="NODE=DRONE",
                    help="a LinkTrack node id on a drone (repeatable; lever arm zero)")
    im.add_argument("--tags", default=None, metavar="TAGS_YAML",
                    help='drone -> {node id: "[x, y, z]"} lever arms (body FLU, m), MILUV\'s tags.yaml keyed by node ids')
    im.add_argument("--ignore-node", action="append", type=int, default=None, metavar="N",
                    help="leave out the ranges of this node id (e.g. an anchor; repeatable)")
    im.add_argument("--uwb-offset", default="0", metavar="SECONDS|auto",
                    help="seconds added to the LinkTrack clock to get the ULog clock (default 0); auto: the offset "
                         "minimising the median |range - estimated distance|")
    im.add_argument("--uwb-clock", choices=("system", "local"), default="system",
                    help="the LinkTrack time stamp: the network's system_time (default) or the module's local_time")
    im.add_argument("--ulog-offset", action="append", default=None, metavar="NAME=SECONDS",
                    help="seconds added to a drone's ULog time (since its log start) to put it on the common clock")
    im.add_argument("--origin", action="append", default=None, metavar="NAME=E,N,U",
                    help="a drone's local-frame origin in the common ENU frame (m; default 0,0,0)")
    im.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    im.set_defaults(func=cmd_import_flight)

    lg = sub.add_parser("log", help="onboard flight logs: export to Parquet/CSV, info")
    lsub = lg.add_subparsers(dest="log_command", required=True, metavar="{export,info}")
    ex = lsub.add_parser("export", help="a flight log as one flat table (Parquet or CSV), one row per record")
    ex.add_argument("log")
    ex.add_argument("--format", choices=("parquet", "csv"), default="parquet",
                    help="parquet (pyarrow: the extra [logs]; default) or csv (no extra)")
    ex.add_argument("--out", default=None, metavar="PATH", help="the table (default: the log's path, suffix of the format)")
    ex.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    ex.set_defaults(func=cmd_log_export)
    inf = lsub.add_parser("info", help="header, records per kind, arrays and time span of a flight log")
    inf.add_argument("log")
    inf.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    inf.set_defaults(func=cmd_log_info)
