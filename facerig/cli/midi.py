"""``facerig midi list`` and ``facerig midi learn``: which MIDI ports there are, and mapping a control by
moving it (SPEC §1, §5).

``learn`` listens on the ports ``--port`` names (every input by default, as ``facerig serve``), shows
what moved (CC number, channel, value range, 14-bit pairs, relative encoders, notes) and, given what the
control is for (``--axis mouth.1``, ``--preset smile``, ``--clip blink``, ``--cue 2.5``, ``--go``,
``--action NAME``), writes the entry into the show folder's midi.toml: created from the mapping in use
when missing, otherwise appended to (the entries it supersedes are replaced), atomically, keeping the
rest of the file as written.  Without a target it only shows what moves.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from facerig.cli.argtypes import positive_float
from facerig.errors import FacerigError

DEFAULT_SHOW = "facerig-show"
AXIS_WORDS = {"x": 0, "y": 1}


def _axis(value: str) -> tuple[str, int]:
    region, sep, axis = value.partition(".")
    if not sep or not region:
        raise argparse.ArgumentTypeError(f"expected REGION.AXIS such as mouth.1 or eyes.x, got {value!r}")
    if axis in AXIS_WORDS:
        return region, AXIS_WORDS[axis]
    if not axis.isdigit():
        raise argparse.ArgumentTypeError(f"{value!r}: the axis is a number (0, 1, ...) or x or y")
    return region, int(axis)


def _number(value: str) -> float:
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {value!r}") from None
    if x != x or x in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {value!r}")
    return x


def add_parser(subparsers) -> argparse.ArgumentParser:
    from facerig.control.midimap import CURVES, NOTE_ACTIONS
    from facerig.wire.midi import RELATIVE_STYLES

    m = subparsers.add_parser(
        "midi", help="MIDI ports and MIDI learn",
        description="List MIDI ports, or map a fader, knob, encoder or pad by moving it (MIDI learn).")
    sub = m.add_subparsers(dest="midi_command", metavar="{list,learn}", parser_class=type(m))
    api_help = "rtmidi API: auto (the first that works), alsa, jack, ... (default auto)"

    ls = sub.add_parser("list", help="print the MIDI input and output ports",
                        description="Print the MIDI input ports (for facerig serve --midi NAME) and output ports "
                                    "(for [midi] output) of the chosen rtmidi API.")
    ls.add_argument("--api", default="auto", help=api_help)

    le = sub.add_parser(
        "learn", help="map a control by moving it",
        description="Listen to MIDI input and show what moves. With a target (--axis, --preset, --clip, --cue, "
                    "--go, --action) the control you move is written into the show folder's midi.toml: move a "
                    "fader or knob through its travel (or turn an encoder both ways) and let go, or hit a pad. "
                    "Example: facerig midi learn --axis mouth.1")
    le.add_argument("--api", default="auto", help=api_help)
    le.add_argument("--port", default="all", help="all (default), an input port NAME, or virtual (a port "
                                                   "called facerig)")
    target = le.add_mutually_exclusive_group()
    target.add_argument("--axis", type=_axis, metavar="REGION.AXIS", help="a latent axis, e.g. mouth.1 or eyes.x")
    target.add_argument("--preset", metavar="NAME", help="a pad that recalls this preset")
    target.add_argument("--clip", metavar="NAME", help="a pad that plays this clip")
    target.add_argument("--cue", metavar="NUMBER", help="a pad that fires this cue (GO)")
    target.add_argument("--go", action="store_true", help="a pad that fires the next cue (GO)")
    target.add_argument("--action", choices=NOTE_ACTIONS, help="a pad for any show action (with --name)")
    le.add_argument("--name", default="", help="--action's preset or clip name or cue number")
    le.add_argument("--show", type=Path, default=Path(DEFAULT_SHOW), help="show folder (default ./facerig-show)")
    le.add_argument("--out", type=Path, help="mapping file to write (default SHOW/midi.toml)")
    le.add_argument("--any-channel", action="store_true", help="map the control on every channel")
    le.add_argument("--keep", action="store_true", help="keep other controls of the same axis (default: the new "
                                                        "control replaces them)")
    le.add_argument("--min", type=_number, help="axis: latent value at the bottom of the travel (default -4)")
    le.add_argument("--max", type=_number, help="axis: latent value at the top (default 4)")
    le.add_argument("--curve", choices=CURVES, help="axis: response curve (default linear)")
    le.add_argument("--shape", type=positive_float, help="axis: how strongly exp/log bend (default 3)")
    le.add_argument("--relative", choices=RELATIVE_STYLES, help="axis: the control is an encoder of this style "
                                                                "(default: detected)")
    le.add_argument("--step", type=positive_float, help="axis, encoder: latent units per tick (default 0.05)")
    le.add_argument("--seconds", type=_number, help="preset: transition time in seconds")
    le.add_argument("--velocity", action="store_true", help="preset, clip: the harder the hit, the quicker the "
                                                            "transition")
    le.add_argument("--loop", action="store_true", help="clip: loop it")
    le.add_argument("--feedback", action="store_true", help="send feedback to this control (motor fader, pad light)")
    le.add_argument("--settle", type=positive_float, default=1.0,
                    help="axis: the control is taken once nothing has moved for this long (s, default 1)")
    le.add_argument("--timeout", type=positive_float, help="give up after this many seconds (default: wait)")
    m.set_defaults(midi_parser=m)
    return m


def run(args: argparse.Namespace) -> int:
    if args.midi_command is None:
        args.midi_parser.print_help()
        return 2
    from facerig.control.midiport import MidiUnavailable, open_system

    try:
        system = open_system(args.api)
    except MidiUnavailable as e:
        raise FacerigError(str(e)) from None
    try:
        if args.midi_command == "list":
            return _list(system)
        return _learn(args, system)
    finally:
        system.close()


def _list(system: Any) -> int:
    print(f"MIDI API: {system.api}")
    for title, names in (("input ports (facerig serve --midi NAME)", system.inputs()),
                         ("output ports ([midi] output = NAME)", system.outputs())):
        print(f"{title}:")
        for n in names or ["(none)"]:
            print(f"  {n}")
    return 0


def _target(args: argparse.Namespace) -> tuple[str, dict[str, Any]] | None:
    """(kind, the entry's keys that do not come from the device), or None to only watch."""
    if args.axis is not None:
        region, axis = args.axis
        keys: dict[str, Any] = {"region": region, "axis": axis}
        for name in ("min", "max", "curve", "shape", "step"):
            if getattr(args, name) is not None:
                keys[name] = getattr(args, name)
        if args.feedback:
            keys["feedback"] = True
        return "axis", keys
    if args.preset is not None:
        action, name = "preset", args.preset
    elif args.clip is not None:
        action, name = "clip", args.clip
    elif args.cue is not None:
        action, name = "cue_go", args.cue
    elif args.go:
        action, name = "cue_go", ""
    elif args.action is not None:
        action, name = args.action, args.name
    else:
        return None
    keys = {"action": action}
    if name:
        keys["name"] = name
    if args.seconds is not None:
        keys["seconds"] = args.seconds
    for flag in ("velocity", "loop", "feedback"):
        if getattr(args, flag):
            keys[flag] = True
    return "pad", keys


def _learn(args: argparse.Namespace, system: Any) -> int:
    from facerig.control import midimap
    from facerig.control.midiport import InputPorts, MidiUnavailable, match_port

    target = _target(args)
    out = args.out or args.show / midimap.MAPPING_NAME
    ports = InputPorts(args.port, system)
    try:
        if args.port == "virtual":
            ports.open_virtual()
        else:
            if args.port != "all" and match_port(args.port, system.inputs()) is None:
                names = ", ".join(repr(n) for n in system.inputs()) or "none"
                raise FacerigError(f"no input port {args.port!r}; input ports: {names} (facerig midi list)")
            ports.poll()
    except MidiUnavailable as e:
        raise FacerigError(str(e)) from None
    try:
        return _listen(args, target, out, ports)
    finally:
        ports.close()


def _listen(args: argparse.Namespace, target: tuple[str, dict[str, Any]] | None, out: Path, ports: Any) -> int:
    import mido

    from facerig.control import midimap

    learner = midimap.Learner()
    what = {None: "showing what moves (Ctrl-C ends)", "axis": "move the control for the axis through its travel, "
            "then let go", "pad": "hit the pad"}[target and target[0]]
    print(f"listening on {', '.join(ports.names()) or 'no port yet (ports that appear are opened)'}: {what}",
          flush=True)
    give_up = None if args.timeout is None else time.monotonic() + args.timeout
    next_poll = time.monotonic() + 1.0
    last_move = None
    shown: set[tuple[str, int, int]] = set()
    while True:
        now = time.monotonic()
        if give_up is not None and now >= give_up:
            if target is None:
                return 0
            raise FacerigError(f"nothing to learn within {args.timeout:g} s: no control moved on "
                               f"{', '.join(ports.names()) or 'any port'}")
        if now >= next_poll:
            before = set(ports.names())
            ports.poll()
            for name in sorted(set(ports.names()) - before):
                print(f"port {name} opened", flush=True)
            next_poll = now + 1.0
        batch = ports.drain()
        if not batch:
            time.sleep(0.01)
        for _, raw in batch:
            try:
                msg = mido.Message.from_bytes(raw)
            except ValueError:
                continue
            moved = _feed(learner, msg)
            if moved is not None:
                last_move = time.monotonic()
                if moved not in shown:
                    shown.add(moved)
                    print(_describe(moved), flush=True)
        if target is None:
            continue
        if target[0] == "pad" and learner.pad() is not None:
            return _write(args, out, learner.pad(), target[1])
        if target[0] == "axis" and last_move is not None and time.monotonic() - last_move >= args.settle:
            found = learner.control(relative=args.relative)
            if found is not None:
                return _write(args, out, found, target[1], learner.summary())


def _feed(learner: Any, msg: Any) -> tuple[str, int, int] | None:
    if msg.type == "control_change":
        learner.feed_cc(msg.channel, msg.control, msg.value)
        return "cc", msg.channel, msg.control
    if msg.type == "pitchwheel":
        learner.feed_bend(msg.channel, msg.pitch)
        return "pitchbend", msg.channel, 0
    if msg.type == "note_on" and msg.velocity > 0:
        learner.feed_note(msg.channel, msg.note, msg.velocity)
        return "note", msg.channel, msg.note
    return None


def _describe(moved: tuple[str, int, int]) -> str:
    kind, ch, num = moved
    if kind == "pitchbend":
        return f"moved: pitch bend, channel {ch + 1}"
    return f"moved: {kind} {num}, channel {ch + 1}"


def _write(args: argparse.Namespace, out: Path, found: Any, keys: dict[str, Any],
           summary: list[str] | None = None) -> int:
    from facerig.config import dump_toml
    from facerig.control import midimap

    for line in summary or []:
        print(f"  {line}")
    entry = dict(found.keys)
    if args.any_channel:
        entry["channel"] = midimap.ANY
    entry |= keys
    template = midimap.mapping_path("", args.show) if not out.exists() else None
    replaced = midimap.add_entry(out, found.table, entry, template=template, replace_axis=not args.keep)
    print(f"learnt {found.summary}; wrote to {out}:")
    print(f"[[{found.table}]]\n{dump_toml(entry)}", end="")
    for table, old in replaced:
        print(f"replaced: [[{table}]] {', '.join(f'{k} = {v!r}' for k, v in old.items())}")
    sys.stdout.flush()
    return 0
