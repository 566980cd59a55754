"""``d2t2 data ...`` and ``d2t2 configs ...``: datasets and the named configs."""

from __future__ import annotations

import argparse

from d2t2.cli.common import json_flag, print_json_last

# --- data ------------------------------------------------------------------------------------


def data_info_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", metavar="SOURCE", help="a Minari dataset id or a path to an .npz")
    json_flag(p)


def data_info(args: argparse.Namespace) -> int:
    from d2t2.data.info import describe, render_summary

    summary = describe(args.source)
    if args.json:
        print_json_last(summary)
    else:
        render_summary(summary)
    return 0


def data_make_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("recipe", metavar="RECIPE", help="frozenlake | tailgate | pointmaze | gambling")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="recipe parameters")
    p.add_argument("--id", default=None, help="dataset id (default: derived from the recipe)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--episodes", type=int, default=None, help="number of episodes")
    p.add_argument("--force", action="store_true", help="replace an existing local dataset")


def data_make(args: argparse.Namespace) -> int:
    from d2t2.collect import make_dataset
    from d2t2.config import parse_overrides

    dataset_id = make_dataset(
        args.recipe,
        dataset_id=args.id,
        seed=args.seed,
        episodes=args.episodes,
        overrides=parse_overrides(args.overrides, "recipe parameter"),
        force=args.force,
    )
    print(dataset_id)
    return 0


# --- configs ---------------------------------------------------------------------------------


def configs_list_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("kind", nargs="?", default=None, help="env | data | stage | experiment")
    json_flag(p)


def configs_list(args: argparse.Namespace) -> int:
    from d2t2.config import list_configs

    listing = list_configs(args.kind)
    if args.json:
        print_json_last(listing)
        return 0
    for kind, names in listing.items():
        print(f"{kind} ({len(names)}):")
        for name in names:
            print(f"  {name}")
    return 0


def configs_show_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", metavar="NAME")
    p.add_argument("--kind", default=None, help="disambiguate when names clash")
    p.add_argument(
        "--resolved", action="store_true", help="compose extends/references, validate, print"
    )


def configs_show(args: argparse.Namespace) -> int:
    from d2t2.config import config_text, find_kind, load_named, to_yaml

    kind = args.kind or find_kind(args.name)
    if args.resolved:
        print(to_yaml(load_named(kind, args.name)), end="")
    else:
        print(config_text(kind, args.name), end="")
    return 0
