"""Selection commands: ``pcal select``, ``pcal annotate``, ``pcal export-queries``,
``pcal store-info``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from cli.common import (
    DATA,
    POINT_CAP,
    STORE,
    console,
    counted,
    counting_progress,
    listed,
    reports_errors,
)
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import OptionError, PcalError
from pcal.fileio import atomic_write_text
from pcal.select.store import LabelStore
from pcal.select.strategies import REDUCTIONS, STRATEGIES, strategy_label
from pcal.serve.server import DEFAULT_HOST, DEFAULT_PORT
from pcal.train.config import DEVICES
from pcal.voxel import ROUNDINGS, check_point_cap

app = typer.Typer()


def print_totals(totals: dict, title: str) -> None:
    """The store's totals: scans, voxels, points, share, per-class labelled points."""
    console.print(f"{title}: {totals['annotated_voxels']:,} voxels annotated "
                  f"({totals['voxels_per_scan']:.2f} per scan, at most "
                  f"{totals['voxels_per_scan_max']}), {totals['open_voxels']:,} open; "
                  f"{totals['labelled_points']:,} of {totals['points']:,} points labelled "
                  f"({100 * totals['labelled_share']:.3f}%)")
    labelled = sorted(((n, c) for n, c in totals["class_counts"].items() if c),
                      key=lambda item: -item[1])
    table = Table("class", "labelled points", title="Labelled points per class")
    for name, count in labelled:
        table.add_row(name, f"{count:,}")
    console.print(table)
    unlabelled = [n for n, c in totals["class_counts"].items() if not c]
    if unlabelled:
        console.print(f"No labelled point yet: {', '.join(unlabelled)}")


@app.command("select", epilog="Example: pcal select --data kitti_u --store labels/ --strategy "
                             "vcd --checkpoint runs/src/best.pt --per-round 1")
@reports_errors
def select_cmd(
    data: Annotated[Path, typer.Option(help="Converted dataset (the pool). E.g. --data kitti_u.")],
    store: Annotated[Path, typer.Option(help="Label store folder (made on first use). E.g. "
                                        "--store labels.")],
    strategy: Annotated[str, typer.Option(help=f"{listed(STRATEGIES)}. E.g. "
                                          "--strategy vcd.")],
    checkpoint: Annotated[Path | None, typer.Option(help="Score with this network's "
                                                    "predictions. E.g. --checkpoint "
                                                    "runs/src/best.pt.")] = None,
    probs: Annotated[Path | None, typer.Option(help="Or read probabilities "
                                               "DIR/SS/NNNNNN.probs.npy (pcal predict "
                                               "--save-probs) or DIR/SS/NNNNNN.npy, (N, C) in "
                                               "class order 1..C. E.g. --probs preds/.")] = None,
    per_round: Annotated[int, typer.Option(help="Voxels chosen per scan this round. E.g. "
                                           "--per-round 1.")] = 1,
    select_voxel_size: Annotated[float, typer.Option(help="Selection voxel size in metres. "
                                                     "E.g. --select-voxel-size 0.25.")] = 0.25,
    select_rounding: Annotated[str, typer.Option(help=f"{listed(ROUNDINGS)}: voxel index "
                                                 "floor(x / d) (the paper), or truncated "
                                                 "toward 0 (the official code). E.g. "
                                                 "--select-rounding trunc.")] = "floor",
    reduce: Annotated[str, typer.Option(help="Reduction of point scores per voxel: "
                                        f"{listed(REDUCTIONS)}. E.g. --reduce mean.")] = "max",
    point_cap: POINT_CAP = "all",
    split: Annotated[str, typer.Option(help="Split to select in. E.g. --split train.")
                     ] = "train",
    seed: Annotated[int, typer.Option(help="Seed of random scores and tie breaks. E.g. "
                                      "--seed 0.")] = 0,
    device: Annotated[str, typer.Option(help=f"{listed(DEVICES)}, for --checkpoint. E.g. "
                                        "--device cuda.")] = "auto",
) -> None:
    """Score every scan's voxels and record a new round of queries (one voxel per scan by default) in the label store."""  # noqa: E501
    from pcal.select.options import RoundOptions, SelectionGrid
    from pcal.select.rounds import probabilities_from_dir, select_round

    if checkpoint is not None and probs is not None:
        raise OptionError("--probs", "give --checkpoint or --probs, not both")
    dataset = UnifiedDataset(data)
    source = None
    if probs is not None:
        source = probabilities_from_dir(probs)
    elif checkpoint is not None:
        from pcal.train.predictor import Predictor

        source = Predictor.load(checkpoint, device, dataset.manifest.class_names).probabilities
    progress, advance = counting_progress("selecting", len(dataset.scan_ids(split)))
    with progress:
        entry = select_round(dataset, LabelStore(store),
                             RoundOptions(strategy, per_round, reduce, seed), source,
                             SelectionGrid(select_voxel_size, select_rounding,
                                           check_point_cap("--point-cap", point_cap)),
                             split, on_scan=advance)
    console.print(f"Round {entry.round} ({strategy_label(strategy, reduce)}): "
                  f"{entry.queried_voxels:,} voxels queried, "
                  f"{entry.queried_points:,} points, in {entry.seconds:.1f} s. "
                  f"Next: pcal annotate --data {data} --store {store} --oracle")


@app.command("annotate", epilog="Examples: pcal annotate --data kitti_u --store labels/ "
                                "--oracle; pcal annotate --data kitti_u --store labels/ --serve "
                                "--checkpoint runs/src/best.pt")
@reports_errors
def annotate_cmd(
    data: DATA,
    store: STORE,
    oracle: Annotated[bool, typer.Option("--oracle", help="Label the open queries from the "
                                         "ground truth (the simulated annotator).")] = False,
    import_dir: Annotated[Path | None, typer.Option("--import", help="Or take a human "
                                                    "annotator's DIR/SS/NNNNNN.label files "
                                                    "(unified ids; only queried points). E.g. "
                                                    "--import annotated/.")] = None,
    serve: Annotated[bool, typer.Option("--serve", help="Or label them yourself in the "
                                        "browser: serve the labelling page until Ctrl-C.")
                     ] = False,
    host: Annotated[str, typer.Option(help="For --serve: the address to listen on (0.0.0.0 "
                                      "for other machines too). E.g. --host 0.0.0.0.")
                    ] = DEFAULT_HOST,
    port: Annotated[int, typer.Option(help="For --serve: the port (the next free one if it "
                                      "is taken). E.g. --port 8765.")] = DEFAULT_PORT,
    checkpoint: Annotated[Path | None, typer.Option(help="For --serve: a model whose "
                                                    "predictions pre-fill each voxel. E.g. "
                                                    "--checkpoint runs/src/best.pt.")] = None,
    device: Annotated[str, typer.Option(help=f"{listed(DEVICES)}, for --checkpoint. E.g. "
                                        "--device cuda.")] = "auto",
    keys: Annotated[Path | None, typer.Option(help="For --serve: a key map file (YAML, a key "
                                              "to a class name a line; default: the digits "
                                              "for the most frequent classes). E.g. --keys "
                                              "keys.yaml.")] = None,
) -> None:
    """Label the open queries of the label store: from the ground truth, from imported files, or by hand on a page in the browser."""  # noqa: E501
    from pcal.select import rounds

    if sum([oracle, import_dir is not None, serve]) != 1:
        raise OptionError("--oracle", "give one of --oracle, --import DIR or --serve")
    if checkpoint is not None and not serve:
        raise OptionError("--checkpoint", "pre-fills the labelling page: give it with --serve")
    if keys is not None and not serve:
        raise OptionError("--keys", "maps the labelling page's keys: give it with --serve")
    dataset = UnifiedDataset(data)
    label_store = LabelStore(store)
    label_store.check(dataset)
    if serve:
        _serve(dataset, label_store, host, port, checkpoint, device, keys)
        return
    source = rounds.oracle if oracle else rounds.labels_from_dir(
        import_dir, dataset.manifest.num_classes)
    progress, advance = counting_progress("annotating", len(dataset.scan_ids(label_store.split)))
    with progress:
        totals = rounds.annotate_round(dataset, label_store, source, on_scan=advance)
    print_totals(totals, f"Store {store}")


def _serve(dataset: UnifiedDataset, store: LabelStore, host: str, port: int,
           checkpoint: Path | None, device: str, keys: Path | None) -> None:
    """``annotate --serve``: the page until Ctrl-C, then what was saved."""
    from pcal.serve.server import serve

    predict = None
    if checkpoint is not None:
        from pcal.train.predictor import Predictor

        predict = Predictor.load(checkpoint, device, dataset.manifest.class_names).labels

    def ready(address: str, session) -> None:
        p = session.progress
        console.print(f"Labelling round {session.round} of {store.root}: "
                      f"{p.total_saved} of {counted(p.total_queried, 'voxel')} saved, in "
                      f"{counted(len(session.scan_ids), 'scan')}. Ctrl-C stops (every saved "
                      "voxel is in the store). Open this address (its token lets you in) in "
                      "a browser:", highlight=False)
        console.print(f"  {address}", highlight=False, soft_wrap=True)

    def refused(reason: str) -> None:
        console.print(f"Refused a connection: {reason}", highlight=False)

    session = serve(dataset, store, host, port, predict, on_ready=ready, on_refused=refused,
                    keys=keys)
    p = session.progress
    done = "the round is annotated" if session.done else \
        f"{p.total_queried - p.total_saved} still open"
    console.print(f"Saved {p.total_saved} of {counted(p.total_queried, 'voxel')} of round "
                  f"{session.round} in {store.root}: {done}.", highlight=False)


@app.command("export-queries", epilog="Example: pcal export-queries --data kitti_u --store "
                                     "labels/ --out queries/")
@reports_errors
def export_cmd(
    data: DATA,
    store: STORE,
    out: Annotated[Path, typer.Option(help="Folder for SS/NNNNNN.json and .ply. E.g. "
                                      "--out queries.")],
) -> None:
    """Export the open queries for a labelling tool: per scan a JSON (voxel keys, bounds, point indices) and a PLY with the queried voxels in red."""  # noqa: E501
    from pcal.select.export import export_queries

    dataset = UnifiedDataset(data)
    label_store = LabelStore(store)
    label_store.check(dataset)
    progress, advance = counting_progress("exporting", len(dataset.scan_ids(label_store.split)))
    with progress:
        written = export_queries(dataset, label_store, out, on_scan=advance)
    console.print(f"Exported the open queries of {counted(written, 'scan')} to {out}; label "
                  f"the queried points, then: pcal annotate --data {data} --store {store} "
                  "--import DIR")


@app.command("store-info", epilog="Example: pcal store-info --store labels --json store.json")
@reports_errors
def store_info_cmd(
    store: STORE,
    json_out: Annotated[Path | None, typer.Option("--json", help="Also write the index as "
                                                  "JSON here. E.g. --json store.json.")
                        ] = None,
) -> None:
    """Show a label store: rounds, budget spent, labelled share, per-class counts."""
    index = LabelStore(store).index
    if json_out is not None:  # first: a closed pipe on stdout must not lose it
        atomic_write_text(json_out, json.dumps(index.to_dict(), indent=2))
    made_for = index.dataset
    data = f"{index.data} (converted from {made_for['source_path']})" if index.data else \
        f"converted from {made_for['source_path']}"
    console.print(f"Label store {store}: task {made_for['task']}, dataset {data}, "
                  f"split {made_for['split']} ({counted(made_for['scans'], 'scan')}), voxel size "
                  f"{index.voxel_size} m ({index.rounding}), points per query: "
                  f"{index.point_cap}")
    table = Table("round", "strategy", "per scan", "voxels", "points", "annotated")
    for r in index.rounds:
        table.add_row(str(r.round), f"{strategy_label(r.strategy, r.reduce)}, {r.mode}",
                      str(r.per_round),
                      f"{r.queried_voxels:,}", f"{r.queried_points:,}",
                      "yes" if r.annotated else "open")
    console.print(table)
    if index.totals:
        print_totals(index.totals, "Totals")
        return
    label_store = LabelStore(store)
    dataset = _dataset_of(label_store)
    if dataset is None:
        console.print(f"Totals: not counted (an annotation stopped before counting them, and "
                      f"the store's dataset {index.data or '(not recorded)'} is not there to "
                      "count them now)", highlight=False)
    else:
        print_totals(label_store.count(dataset).to_dict(), "Totals (counted now: the last "
                     "annotation stopped before it counted them)")


def _dataset_of(store: LabelStore) -> UnifiedDataset | None:
    """The converted dataset the store records, where it is still there and is the store's."""
    if not store.index.data:
        return None
    try:
        dataset = UnifiedDataset(store.index.data)
        store.check(dataset)
    except PcalError:
        return None
    return dataset
