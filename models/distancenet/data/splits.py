"""Train/validation/test splits: the paper's two KITTI splits and the built-in synthetic data set's.

Kreuzig et al. (2019) train and test on disjoint KITTI odometry sequences. Sequence 01 (highway) is in neither
split: many of its 10-frame windows exceed the ordinal head's 15.5 m range (73% of them, up to 24.6 m).
The paper's splits have no validation sequences; their "val" lists are empty.
"""

SYNTH_VAL = 1
SYNTH_TEST = 2

SPLITS = {
    "paper-a": {"train": ["00", "02", "08", "09"], "val": [], "test": ["03", "04", "05", "06", "07", "10"]},
    "paper-b": {"train": ["00", "02", "03", "04", "05", "06", "07", "08"], "val": [], "test": ["09", "10"]},
    # The built-in set's default of 8 sequences; resolve_split("synth", ...) applies the same rule to however
    # many sequences a synthetic root holds: the last 2 test, the one before validation, the rest train.
    "synth": {"train": ["00", "01", "02", "03", "04"], "val": ["05"], "test": ["06", "07"]},
}


def _synth_split(sequences):
    if len(sequences) < SYNTH_VAL + SYNTH_TEST + 1:
        raise ValueError(f"split 'synth' needs at least {SYNTH_VAL + SYNTH_TEST + 1} sequences (train, "
                         f"{SYNTH_VAL} val, {SYNTH_TEST} test), got {len(sequences)}: {sequences}")
    train_end = len(sequences) - SYNTH_VAL - SYNTH_TEST
    return {"train": sequences[:train_end], "val": sequences[train_end:train_end + SYNTH_VAL],
            "test": sequences[train_end + SYNTH_VAL:]}


def resolve_split(name, available_sequences):
    """The split `name` as {"train": [...], "val": [...], "test": [...]} of sequence names.

    available_sequences: the sequences present (a cache's or a KITTI root's, e.g. Cache.sequences). A paper
    split naming a sequence that is absent raises DataError; "synth" is derived from the sequences present
    (sorted), so it fits any number of rendered sequences >= 4.
    """
    from .kitti import DataError

    available = sorted({_sequence_name(sequence) for sequence in available_sequences})
    if name not in SPLITS:
        raise ValueError(f"unknown split {name!r}; expected one of {sorted(SPLITS)}")
    if name == "synth":
        return _synth_split(available)
    split = {part: list(sequences) for part, sequences in SPLITS[name].items()}
    missing = sorted({sequence for sequences in split.values() for sequence in sequences} - set(available))
    if missing:
        raise DataError(f"split {name!r} needs sequences {missing}, which are absent; available: {available}")
    return split


def _sequence_name(sequence):
    # KITTI names are two digits; accept 3 for "03" so callers may pass ints.
    if isinstance(sequence, int) and not isinstance(sequence, bool):
        return f"{sequence:02d}"
    if not isinstance(sequence, str):
        raise TypeError(f"resolve_split: sequence names must be str (or int), got {type(sequence).__name__}")
    return sequence
