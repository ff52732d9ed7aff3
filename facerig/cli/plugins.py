"""``facerig plugins``: every discovered region model, controller and sink, with any load error."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> argparse.ArgumentParser:
    return subparsers.add_parser(
        "plugins", help="list region models, controllers and sinks, with any load error",
        description="List every discovered plugin of the facerig.regions, facerig.controllers and facerig.sinks "
                    "entry-point groups, its distribution, and any load error.")


def run(args: argparse.Namespace) -> int:
    from facerig.registry import REGIONS, Registry

    infos = Registry().all()
    if not infos:
        print("no plugins found (is facerig installed? pip install -e .)")
        return 1
    width = max(len(i.name) for i in infos)
    group = None
    for info in infos:
        if info.group != group:
            group = info.group
            print(f"{group}:")
        state = "ok" if info.ok else f"ERROR: {info.error}"
        if info.ok and info.group == REGIONS:  # region models: can `facerig train` train it?
            state += ", trainable" if info.obj.is_trainable() else ", not trainable"
        print(f"  {info.name:<{width}}  {info.distribution} {info.version}  {info.value}  {state}")
    return 0
