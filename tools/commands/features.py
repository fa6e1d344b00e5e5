"""``gesturestream features CORPUS -o STORE``: the training feature store (see
models/dataset/feature_store.py), rebuilt only when the corpus or the settings change."""

from __future__ import annotations

import argparse
from pathlib import Path

from gesturestream.models.dataset.feature_store import NORMALISATIONS, FeatureStoreConfig, build_feature_store


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("corpus", type=Path, help="corpus root holding trn/ (and val/) in the GENEA 2022 layout")
    parser.add_argument("-o", "--output", type=Path, required=True, help="store directory")
    parser.add_argument("--normalisation", choices=NORMALISATIONS, default="zscore")
    parser.add_argument("--validation-fraction", type=float, default=0.1, help="used when the corpus has no val/ split")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--force", action="store_true", help="rebuild even if up to date")
    parser.add_argument(
        "--augment",
        type=int,
        default=0,
        metavar="N",
        help="N channel-augmented copies of each training take's audio (noise, level, band, room; needs the train extra)",
    )


def run(args: argparse.Namespace) -> int:
    config = FeatureStoreConfig(
        normalisation=args.normalisation,
        validation_fraction=args.validation_fraction,
        seed=args.seed,
        augment_copies=args.augment,
    )
    out = build_feature_store(args.corpus, args.output, config, force=args.force)
    print(f"features: store at {out}")
    return 0
