"""Mixed data specs: parts joined by " + ", each repeated N* times, opened lazily."""

from __future__ import annotations

import pytest

from u2rle.data import MixedSamples, open_spec, split_mix

SYN = "synthetic:n=10,seed=0,val_size=2,test_size=2"


def test_split_mix_reads_parts_and_repeats():
    assert split_mix(SYN) == [(1, SYN)]
    assert split_mix(f"{SYN} + 17*zind:/d,selection=all") == [(1, SYN), (17, "zind:/d,selection=all")]
    assert split_mix("3 * synthetic:n=2") == [(3, "synthetic:n=2")]
    # a plus without spaces belongs to an option value (room lists)
    assert split_mix("synthetic:n=2,appearance_rooms=a+b") == [(1, "synthetic:n=2,appearance_rooms=a+b")]
    for bad in (f"{SYN} + ", f"0*{SYN}"):
        with pytest.raises(ValueError, match="data spec"):
            split_mix(bad)


def test_mixed_samples_index_every_copy_of_every_part_in_order(zind_root):
    zind = (f"zind:{zind_root},selection=all,require_flat_ceiling=false,val_fraction=0.15,test_fraction=0.35,"
            "split_seed=2")
    syn = open_spec(SYN, split="train")
    real = open_spec(zind, split="train")
    mix = open_spec(f"{SYN} + 3*{zind}", split="train")  # the split reaches every part
    assert isinstance(mix, MixedSamples)
    assert len(mix) == len(syn) + 3 * len(real) and len(real) > 0
    want = [s.name for s in syn] + [s.name for s in real] * 3
    assert [s.name for s in mix] == want
    assert mix.locate(len(syn) + len(real) + 1) == (1, 1)  # copy 1, sample 1
    assert mix.locate(-1) == (1, len(real) - 1)
    with pytest.raises(IndexError):
        mix[len(mix)]
    assert mix.skipped == real.skipped  # what a part skipped is reported by the mix
    # the test split of the same mix holds no training room
    test_names = {s.name for s in open_spec(f"{SYN} + 3*{zind}", split="test")}
    assert test_names.isdisjoint(s.name for s in real)


def test_a_single_repeated_part_is_a_mix_and_repeat_must_be_positive():
    one = open_spec(SYN, split="val")
    twice = open_spec(f"2*{SYN}", split="val")
    assert [s.name for s in twice] == [s.name for s in one] * 2
    with pytest.raises(ValueError, match="repeat must be >= 1"):
        MixedSamples([(one, 0)])


def test_the_stage_cache_fingerprints_every_part_of_a_mix(tmp_path):
    # a changed annotation file in the mix's folder part must change the key of a stage
    # trained on the mix (the spec text alone would not)
    import os

    from pipelines.stage_cache import data_fingerprint

    folder = tmp_path / "pano"
    (folder / "label_cor").mkdir(parents=True)
    label = folder / "label_cor" / "a.txt"
    label.write_text("1 2\n")
    spec = f"{SYN} + 2*horizonnet:{folder}"
    before = data_fingerprint(spec)
    assert data_fingerprint(spec) == before
    label.write_text("1 2\n3 4\n")
    os.utime(label, (1_000_000_000, 1_000_000_000))
    assert data_fingerprint(spec) != before
