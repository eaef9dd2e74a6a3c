"""`unidex-bench hardware`: the real robot (tactile calibration, device check, the Table 1 trial protocol
and its table, the twin's consistency check), on a rig file or on the digital twin."""

from __future__ import annotations

from pathlib import Path

from unidex_bench.cli.options import NON_NEGATIVE, POSITIVE, POSITIVE_FLOAT


def add_commands(sub) -> None:
    from unidex_bench.real.table1 import TABLE1_SEEN, TABLE1_UNSEEN, TRIALS_PER_OBJECT

    hw = sub.add_parser("hardware", help="the real robot: tactile calibration, device check, the Table 1 trial "
                        "protocol and its table, on a rig file or on the digital twin (--twin)")
    hws = hw.add_subparsers(dest="hardware_command", required=True)

    def robot(p):
        g = p.add_mutually_exclusive_group(required=True)
        g.add_argument("--rig", type=Path, help="the rig file (JSON: drivers and calibration files)")
        g.add_argument("--twin", action="store_true", help="the digital twin (a simulated rig)")

    cal = hws.add_parser("calibrate", help="per-sensor tactile thresholds: 1.0 N for 10 s, mean raw output")
    robot(cal)
    cal.add_argument("--out", type=Path, default=Path("outputs/hardware/tactile_calibration.json"))
    cal.add_argument("--seconds", type=POSITIVE_FLOAT, default=10.0, help="loaded seconds per sensor (paper: 10)")
    chk = hws.add_parser("check", help="connect every device, read them at 20 Hz and report rates, ages, bits")
    robot(chk)
    chk.add_argument("--tactile-calibration", type=Path, default=None)
    chk.add_argument("--seconds", type=POSITIVE_FLOAT, default=2.0)
    tri = hws.add_parser("trial", help="the hardware trial protocol: shared seeded placements, blind randomized "
                         "policy order, operator judgement, resumable records")
    robot(tri)
    tri.add_argument("--policy", action="append", required=True, metavar="LABEL=SPEC",
                     help="a policy to compare (twice for Table 1), e.g. pcd_contact=assets/checkpoints/act_pcd_contact_cpu")
    tri.add_argument("--objects", nargs="+", default=TABLE1_SEEN + TABLE1_UNSEEN,
                     help="default: Table 1's six seen and five unseen objects")
    tri.add_argument("--trials", type=POSITIVE, default=TRIALS_PER_OBJECT, help="placements per object (paper: 10)")
    tri.add_argument("--schedule-seed", type=NON_NEGATIVE, default=0)
    tri.add_argument("--out", type=Path, default=Path("outputs/hardware/session"))
    tri.add_argument("--tactile-calibration", type=Path, default=None,
                     help="from `hardware calibrate` (the twin calibrates itself when omitted)")
    tri.add_argument("--max-steps", type=POSITIVE, default=200, help="ticks per run at 20 Hz (200: 10 s)")
    tri.add_argument("--twin-realistic-sensors", action="store_true",
                     help="twin only: L515-like depth noise and latency, noisy tactile counts")
    tri.add_argument("--twin-simulation-bounds", action="store_true",
                     help="twin only: safety checks that do not bind (no limit margins, step or velocity caps), so "
                          "the twin moves as the simulator does; never for a robot")
    tab = hws.add_parser("table", help="Table 1 from a session's records: k/n per object, seen/unseen/overall, "
                         "Wilson intervals, paired test")
    tab.add_argument("session", type=Path)
    tab.add_argument("--out", type=Path, default=None, help="file stem (default SESSION/table_1)")
    con = hws.add_parser("consistency", help="one policy through the twin's hardware path and through the "
                         "simulation evaluator on the same placements, compared placement by placement")
    con.add_argument("--policy", required=True)
    con.add_argument("--objects", nargs="+", default=["005_tomato_soup_can", "004_sugar_box", "025_mug"])
    con.add_argument("--per-object", type=POSITIVE, default=10)
    con.add_argument("--settings", nargs="+", default=["ideal", "sensors", "hardware_safety", "batch1", "jitter"],
                     choices=["ideal", "sensors", "hardware_safety", "batch1", "jitter"],
                     help="twin settings (ideal, sensors, hardware_safety) and the simulator's own controls "
                          "(batch1: one worker; jitter: camera points moved by 0.1 um)")
    con.add_argument("--out", type=Path, default=Path("outputs/hardware/consistency"))
    con.add_argument("--workers", type=POSITIVE, default=2)
    hw.set_defaults(command_handler=_hardware)


def _hardware(args) -> int:
    from unidex_bench.real import commands

    c = args.hardware_command
    if c == "calibrate":
        commands.cmd_calibrate(args.rig, args.twin, args.out, args.seconds)
    elif c == "check":
        return commands.cmd_check(args.rig, args.twin, args.tactile_calibration, args.seconds)
    elif c == "trial":
        commands.cmd_trial(args.rig, args.twin, args.policy, args.objects, args.trials, args.schedule_seed, args.out,
                           args.tactile_calibration, args.max_steps, args.twin_realistic_sensors,
                           args.twin_simulation_bounds)
        commands.cmd_table(args.out, None)
    elif c == "table":
        commands.cmd_table(args.session, args.out)
    elif c == "consistency":
        commands.cmd_consistency(args.policy, args.objects, args.per_object, args.out, args.settings, args.workers)
    return 0
