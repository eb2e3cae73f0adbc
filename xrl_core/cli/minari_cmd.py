"""``xrl export-minari`` and ``xrl import-minari``: datasets to and from Minari (xrl_core.data.minari_io)."""

from __future__ import annotations

import sys

from xrl_core.cli.common import add_env_module_option, add_json_option, print_json, progress_bar
from xrl_core.cli.paths import FILE, FOLDER, path_role
from xrl_core.data.dataset import load_dataset, save_dataset
from xrl_core.data.minari_io import (
    EXPORT_FORMATS,
    check_dataset_id,
    check_export_dir,
    check_export_space,
    export_dataset_id,
    export_minari,
    import_minari,
    read_minari_facts,
)
from xrl_core.envs.replay import verify_replay
from xrl_core.foundations.errors import InvalidParameterError
from xrl_core.foundations.io import check_writable


def register(sub) -> None:
    p = sub.add_parser("export-minari", help="write a dataset as a Minari dataset folder (seeds kept per episode)")
    path_role(p.add_argument("dataset", metavar="DATASET", help="an xrl dataset .parquet"), "in", FILE)
    path_role(p.add_argument("--out", required=True, metavar="DIR",
                             help="the Minari dataset folder to create (put it under $MINARI_DATASETS_PATH/<id> for"
                                  " minari.load_dataset)"), "out", FOLDER)
    p.add_argument("--dataset-id", metavar="ID", help="Minari dataset id (default: the folder's path below the local"
                   " Minari store when --out lies there, as Minari reads it; else xrl/<env id>/<file stem>-v0)")
    p.add_argument("--format", choices=list(EXPORT_FORMATS), default=EXPORT_FORMATS[0],
                   help=f"Minari storage (default: {EXPORT_FORMATS[0]})")
    add_env_module_option(p)  # the dataset's env may be the user's own
    add_json_option(p)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("import-minari", help="read a Minari dataset (a folder, or an id in the local Minari store)"
                                             " into an xrl dataset")
    path_role(p.add_argument("source", metavar="PATH_OR_ID",
                             help="a Minari dataset folder, or a dataset id found in the local store (never"
                                  " downloaded)"), "in", FOLDER)
    path_role(p.add_argument("--out", required=True, metavar="FILE.parquet", help="the dataset file to write"),
              "out", FILE)
    p.add_argument("--env", metavar="ID", help="the env the episodes are of (default: read from the dataset)")
    add_env_module_option(p)
    p.add_argument("--verify", action="store_true",
                   help="replay every episode that has a seed and check it reproduces the recorded one")
    add_json_option(p)
    p.set_defaults(func=cmd_import)


def cmd_export(args) -> int:
    if args.dataset_id is not None:
        check_dataset_id(args.dataset_id)
    check_export_dir(args.out)
    ds = load_dataset(args.dataset)
    dataset_id = export_dataset_id(ds, args.out, args.dataset_id)
    check_export_space(ds, args.out)  # before the bar starts: a disk too small is one line
    with progress_bar(len(ds), "exporting to Minari", unit="episode") as update:
        out = export_minari(ds, args.out, dataset_id=dataset_id, data_format=args.format, progress=update)
    seeded = sum(t.replayable for t in ds)
    summary = {"out": str(out), "dataset_id": dataset_id, "format": args.format,
               "episodes": len(ds), "steps": ds.total_steps, "episodes_with_seed": seeded}
    if args.json:
        print_json(summary)
    print(f"wrote {out}: {len(ds)} episodes, {ds.total_steps} steps as Minari dataset {summary['dataset_id']}"
          f" ({args.format}); {seeded} carry their reset seed", file=sys.stderr)
    return 0


def cmd_import(args) -> int:
    if not str(args.out).endswith(".parquet"):
        raise InvalidParameterError(f"--out {args.out}: datasets are Parquet files; give a name ending in .parquet")
    check_writable(args.out)
    facts = read_minari_facts(args.source, env_id=args.env)  # refused here, before any episode is read
    with progress_bar(facts.total_episodes, f"reading {facts.dataset_id}", unit="episode") as update:
        ds = import_minari(args.source, env_id=args.env, progress=update)
    seeded = [t for t in ds if t.replayable]
    if args.verify:
        with progress_bar(len(seeded), "verifying replay", unit="episode") as update:
            for i, traj in enumerate(seeded):
                verify_replay(traj, ds.env_id)
                update(i + 1)
    path = save_dataset(ds, args.out)
    missing = len(ds) - len(seeded)
    summary = {"out": str(path), "env_id": ds.env_id, "episodes": len(ds), "steps": ds.total_steps,
               "episodes_with_seed": len(seeded), "episodes_without_seed": missing, "verified": bool(args.verify)}
    if args.json:
        print_json(summary)
    replay = ("every episode replays exactly from its seed" if not missing else
              f"{missing} episode{' has' if missing == 1 else 's have'} no seed: {'it ranks' if missing == 1 else 'they rank'},"
              " but cannot be replayed, branched or rendered")
    print(f"wrote {path}: {len(ds)} episodes of {ds.env_id}, {ds.total_steps} steps; {replay}"
          + ("; replay verified" if args.verify and seeded else ""), file=sys.stderr)
    return 0
