"""Offline trajectory bank: file layout, augmentation, k-means vocabularies and exact retrieval.

Imports numpy and torch only (never ``pipeline`` or ``dawam``). See ``docs/bank.md``.
"""

from bank.augment import (
                          augment_experts,
                          interpolate_2hz_to_10hz,
                          mirror,
                          perturb_heading,
                          perturb_lateral,
                          perturb_longitudinal,
                          resample_10hz_to_2hz,
)
from bank.io import BankFormatError, TrajectoryBank, load_bank, load_vocab, write_bank, write_vocab
from bank.kmeans import KMeansResult, build_vocabulary, coverage  # (the kmeans function: bank.kmeans.kmeans)
from bank.retrieval import DISTANCES, Retriever, pairwise_distance
from bank.schema import BANK_VERSION, META_FIELDS, Command, SourceKind, TrajCol

__all__ = [
    "BANK_VERSION", "DISTANCES", "META_FIELDS", "BankFormatError", "Command", "KMeansResult", "Retriever",
    "SourceKind", "TrajCol", "TrajectoryBank", "augment_experts", "build_vocabulary", "coverage",
    "interpolate_2hz_to_10hz", "load_bank", "load_vocab", "mirror", "pairwise_distance",
    "perturb_heading", "perturb_lateral", "perturb_longitudinal", "resample_10hz_to_2hz", "write_bank",
    "write_vocab",
]
