"""``dawam-pipeline``: driving logs → scene shards → bank, labels, hard negatives and inspection.

Every subcommand loads a validated config (TOML via ``--config`` and/or flags; unknown keys are rejected) and calls
one library function. Run ``dawam-pipeline STAGE --help`` for every flag.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from dawam_core.cli import EXIT_OK, EXIT_PARTIAL, ArgumentParser, HelpFormatter, run_command
from dawam_core.config import add_config_args, load_config, overrides_from_args


def _config_arg(p: argparse.ArgumentParser, table: str, cls: type) -> None:
    p.add_argument("--config", type=Path, default=None,
                   help=f"TOML config file (keys at top level or in a [{table}] table); flags override it")
    p.set_defaults(config_cls=cls, config_table=table)  # docs/cli.md lists the keys from these


def _config_flags(p: argparse.ArgumentParser, table: str, cls: type) -> None:
    """``--config FILE.toml`` plus one flag per field of the stage's config dataclass."""
    _config_arg(p, table, cls)
    add_config_args(p, cls)


def _load(cls: type, args: argparse.Namespace, table: str, extra: dict[str, Any] | None = None) -> Any:
    ov = overrides_from_args(args, cls)
    ov.update(extra or {})
    return load_config(cls, args.config, ov, table=table)


def _exit(man: dict[str, Any], produced: int) -> int:
    """0 when every input was used; 1 when some input was rejected or nothing was produced (docs/cli.md)."""
    return EXIT_PARTIAL if man.get("rejected") or not produced else EXIT_OK


# -- subcommands -------------------------------------------------------------------------------------------------


def _cmd_synth(args: argparse.Namespace) -> int:
    from pipeline.sources.synth import SynthConfig
    from pipeline.stages.synth import run_synth

    cfg = _load(SynthConfig, args, "synth")
    man = run_synth(args.out, num_logs=args.logs, seed=args.seed, cfg=cfg, workers=args.workers, force=args.force)
    return _exit(man, man["counts"]["logs"] or not args.logs)


def _cmd_import_av2(args: argparse.Namespace) -> int:
    from pipeline.stages.import_av2 import ImportAv2Config, run_import_av2

    man = run_import_av2(args.log_dirs, args.out, _load(ImportAv2Config, args, "import_av2"))
    return _exit(man, man["counts"]["logs_written"])


def _cmd_import_navsim(args: argparse.Namespace) -> int:
    from pipeline.stages.import_navsim import ImportNavsimConfig, run_import_navsim

    man = run_import_navsim(args.logs, args.maps, args.out, sensor_blobs=args.sensor_blobs, filter_path=args.filter,
                            cfg=_load(ImportNavsimConfig, args, "import_navsim"))
    return _exit(man, man["counts"]["logs_written"])


def _cmd_convert(args: argparse.Namespace) -> int:
    from pipeline.stages.convert import ConvertConfig, run_convert

    extra: dict[str, Any] = {}
    if args.split:
        extra["splits"] = tuple(args.split)
    scene_ov = {k: v for k, v in (("stride_s", args.stride_s), ("max_agents", args.max_agents)) if v is not None}
    if scene_ov:
        extra["scenes"] = scene_ov
    cfg = _load(ConvertConfig, args, "convert", extra)
    man = run_convert(args.logs, args.out, cfg)
    return _exit(man, man["counts"]["logs_converted"])


def _cmd_info(args: argparse.Namespace) -> int:
    from pipeline.stages.info import describe

    print(describe(args.dir))
    return 0


def _cmd_score_scene(args: argparse.Namespace) -> int:
    import numpy as np

    from pipeline.pdm import score_scene_file
    from pipeline.stages.label import load_trajectories

    cands = load_trajectories(args.candidates) if args.candidates else None
    labels = score_scene_file(args.scene, cands, args.mode, args.out)
    print(f"score-scene: {len(labels.pdms)} candidates, mean PDMS {float(np.mean(labels.pdms)):.4f} -> {args.out}")
    return 0


def _cmd_label(args: argparse.Namespace) -> int:
    from pipeline.stages.label import LabelStageConfig, run_label, run_label_candidates

    cfg = _load(LabelStageConfig, args, "label")
    if args.candidates is not None:
        man = run_label_candidates(args.shards, args.candidates, args.out, cfg)
    else:
        man = run_label(args.shards, args.vocab, args.out, cfg)
    return _exit(man, man["counts"]["shards_labelled"])


def _cmd_build_bank(args: argparse.Namespace) -> int:
    from pipeline.stages.build_bank import BuildBankConfig, run_build_bank

    cfg = _load(BuildBankConfig, args, "build_bank")
    run_build_bank(args.shards, args.out, cfg)
    return 0


def _cmd_mine(args: argparse.Namespace) -> int:
    from pipeline.mining import MineConfig
    from pipeline.stages.mine import run_mine

    cfg = _load(MineConfig, args, "mine")
    man = run_mine(args.shards, args.bank, args.out, cfg)
    return _exit(man, man["counts"]["shards_mined"])


def _cmd_inspect(args: argparse.Namespace) -> int:
    from pipeline.stages.inspect import InspectConfig, run_inspect

    cfg = _load(InspectConfig, args, "inspect")
    run_inspect(args.neg_dir, args.out, cfg, scene=args.scene)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = ArgumentParser(prog="dawam-pipeline", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True, metavar="STAGE")

    def add(name: str, help_text: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=help_text, description=help_text,
                              formatter_class=HelpFormatter)

    # synth
    p = add("synth", "Write deterministic synthetic driving logs (MCAP, layout v1) with a rendered front camera.")
    p.add_argument("--out", type=Path, required=True, help="output directory for the .mcap logs")
    p.add_argument("--logs", type=int, default=8, help="number of logs")
    p.add_argument("--seed", type=int, default=0, help="seed: same seed, identical bytes")
    p.add_argument("--workers", type=int, default=0, help="worker processes (0 = inline)")
    p.add_argument("--force", action="store_true", help="rewrite logs that are already complete")
    from pipeline.sources.synth import SynthConfig

    _config_flags(p, "synth", SynthConfig)
    p.set_defaults(func=_cmd_synth)

    # import-av2
    p = add("import-av2", "Convert Argoverse 2 sensor logs into layout-v1 MCAP logs (needs the 'av2' extra).")
    p.add_argument("log_dirs", nargs="+", type=Path, help="AV2 log directories (or a folder of them)")
    p.add_argument("--out", type=Path, required=True, help="output directory for the .mcap logs")
    from pipeline.stages.import_av2 import ImportAv2Config

    _config_flags(p, "import_av2", ImportAv2Config)
    p.set_defaults(func=_cmd_import_av2)

    # import-navsim
    p = add("import-navsim", "Convert NAVSIM / OpenScene logs (+ nuPlan maps, CAM_F0 blobs) into layout-v1 MCAP logs.")
    p.add_argument("--logs", type=Path, required=True, help="navsim_logs/<split> folder of .pkl logs (or one .pkl)")
    p.add_argument("--sensor-blobs", type=Path, default=None,
                   help="sensor_blobs/<split> folder (CAM_F0 frames); without it the logs get no camera")
    p.add_argument("--maps", type=Path, required=True, help="nuPlan maps root ($NUPLAN_MAPS_ROOT)")
    p.add_argument("--filter", type=Path, default=None,
                   help="NAVSIM scene-filter YAML (or a .txt of tokens): which logs and scenes to import")
    p.add_argument("--out", type=Path, required=True, help="output directory for the .mcap logs")
    from pipeline.stages.import_navsim import ImportNavsimConfig

    _config_flags(p, "import_navsim", ImportNavsimConfig)
    p.set_defaults(func=_cmd_import_navsim)

    # convert
    from pipeline.stages.convert import ConvertConfig

    p = add("convert", "Cut MCAP logs into scenes and write WebDataset-layout tar shards (one per log).")
    p.add_argument("logs", nargs="+", type=Path, help=".mcap files or directories containing them")
    p.add_argument("--out", type=Path, required=True, help="shard directory")
    p.add_argument("--split", action="append", metavar="NAME=GLOB",
                   help="assign logs whose file name matches GLOB to split NAME (repeatable, first match wins)")
    p.add_argument("--stride-s", type=float, default=None, help="seconds between scene t0s (default 0.5)")
    p.add_argument("--max-agents", type=int, default=None, help="agent slots per scene (default 128)")
    _config_arg(p, "convert", ConvertConfig)
    add_config_args(p, ConvertConfig, skip=("splits",))
    p.set_defaults(func=_cmd_convert)

    # info
    p = add("info", "Summarise a stage output directory: counts, splits, sizes, per-log table, rejected inputs.")
    p.add_argument("dir", type=Path, help="an output directory with a manifest.json")
    p.set_defaults(func=_cmd_info)

    # build-bank
    p = add("build-bank", "Collect expert futures into a trajectory bank and cluster k-means vocabularies.")
    p.add_argument("shards", nargs="+", type=Path, help="shard directories")
    p.add_argument("--out", type=Path, required=True, help="bank directory")
    from pipeline.stages.build_bank import BuildBankConfig

    _config_flags(p, "build_bank", BuildBankConfig)
    p.set_defaults(func=_cmd_build_bank)

    # label
    p = add("label", "Label a trajectory set (K×8×3 .npy) in every scene, or each scene's own candidate set (.npz "
                     "keyed by scene id), with NAVSIM PDM factors.")
    p.add_argument("shards", type=Path, help="shard directory")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--vocab", type=Path, help="K×8×3 .npy trajectories labelled in every scene (e.g. "
                     "BANK/vocab_4096.npy)")
    src.add_argument("--candidates", type=Path, metavar="FILE.npz",
                     help="per-scene candidate sets: one K×8×3 array per scene id (NAVSIM scenes: the token), same K "
                     "for all, t0 rear-axle frame; scenes without a key are skipped")
    p.add_argument("--out", type=Path, required=True, help="label directory")
    from pipeline.stages.label import LabelStageConfig

    _config_flags(p, "label", LabelStageConfig)
    p.set_defaults(func=_cmd_label)

    # score-scene
    p = add("score-scene", "Label candidates of one plain-array scene (.npz, NAVSIM golden format).")
    p.add_argument("scene", type=Path, help="scene .npz (docs/formats.md)")
    p.add_argument("--candidates", type=Path, default=None, help="K×8×3 .npy (default: the scene's 'candidates')")
    p.add_argument("--mode", choices=["v1", "v2"], default="v1", help="v1 = PDMS (NAVSIM v1.1), v2 = EPDMS")
    p.add_argument("--out", type=Path, required=True, help="output .npz, one array per label")
    p.set_defaults(func=_cmd_score_scene)

    # mine
    p = add("mine", "Mine expert-proximate unsafe hard negatives from a trajectory bank.")
    p.add_argument("shards", type=Path, help="shard directory")
    p.add_argument("--bank", type=Path, required=True, help="bank directory (from build-bank)")
    p.add_argument("--out", type=Path, required=True, help="negatives directory")
    from pipeline.mining import MineConfig

    _config_flags(p, "mine", MineConfig)
    p.set_defaults(func=_cmd_mine)

    # inspect
    p = add("inspect", "Draw mined negatives: BEV PNGs, an HTML gallery with charts, or an MCAP for Foxglove.")
    p.add_argument("neg_dir", type=Path, help="negatives directory (from mine)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--scene", default=None, help="one scene id (default: a gallery over all scenes)")
    from pipeline.stages.inspect import InspectConfig

    _config_flags(p, "inspect", InspectConfig)
    p.set_defaults(func=_cmd_inspect)
    return ap


def main(argv: list[str] | None = None) -> int:
    return run_command("dawam-pipeline", build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
