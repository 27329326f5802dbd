"""The training corpus (station.objects.corpus): size, the train / validation split, what it leaves out, and that
every source builds solid, simulable objects."""

import numpy as np
import pytest

from station.objects import corpus, list_objects, make_object
from station.objects.library import families_of_split


def test_the_corpus_holds_over_a_thousand_shapes_split_by_shape():
    train, val = list_objects("corpus"), list_objects("corpus_val")
    assert len(train) + len(val) >= 1000
    assert not set(train) & set(val)
    assert len(set(train)) == len(train) and len(set(val)) == len(val)
    assert all(int(n.rsplit("_", 1)[1]) % corpus.VAL_EVERY == 0 for n in val)
    assert 0.08 < len(val) / (len(train) + len(val)) < 0.12
    assert sum(n.startswith("corpus/urdf_") for n in train + val) == corpus.URDF_COUNT - len(corpus.URDF_EXCLUDED)


def test_no_evaluation_family_or_scan_is_in_the_corpus():
    sources = set(corpus.SOURCES)
    assert not sources & set(families_of_split("novel"))
    assert set(corpus.HOUSEHOLD) <= set(families_of_split("seen"))
    assert not any("ycb" in n for n in list_objects("corpus") + list_objects("corpus_val"))


def test_the_excluded_random_urdfs_are_exactly_those_that_cannot_be_objects():
    assert corpus.check_urdfs().keys() == corpus.URDF_EXCLUDED.keys()


@pytest.mark.parametrize("source", list(corpus.SOURCES))
def test_every_source_builds_simulable_solids(source):
    names = [n for n in list_objects("corpus") if n.startswith(f"corpus/{source}_")][:3]
    assert names
    for name in names:
        obj = make_object(name)
        assert obj.split == "corpus" and obj.family == source
        assert obj.visual_mesh.is_watertight
        assert corpus.MASS_RANGE[0] - 1e-9 <= obj.mass <= corpus.MASS_RANGE[1] + 1e-9
        assert 1 <= len(obj.convex_pieces) <= 40
        assert abs(obj.visual_mesh.center_mass).max() < 1e-6  # O is the centre of mass
        extents = np.sort(obj.visual_mesh.extents)
        assert 0.008 < extents[0] and extents[2] < 0.26


def test_objects_are_a_function_of_their_name():
    a = corpus.make_corpus_object("corpus/urdf_0001")
    b = corpus.make_corpus_object("corpus/urdf_0001")
    c = corpus.make_corpus_object("corpus/urdf_0002")
    assert np.array_equal(a.visual_mesh.vertices, b.visual_mesh.vertices) and a.mass == b.mass
    assert a.params["source"] == "pybullet_data/random_urdfs/001"
    assert not np.array_equal(a.visual_mesh.extents, c.visual_mesh.extents)


def test_household_boxes_reach_the_widths_only_side_grasps_hold():
    widths = [np.sort(make_object(n).visual_mesh.extents)[1] for n in list_objects("corpus")
              if n.startswith("corpus/box_")]
    assert max(widths) > 0.15 and np.mean(np.array(widths) > 0.09) > 0.3


@pytest.mark.parametrize("name, message", [
    ("corpus/teapot_0001", "unknown source"),
    ("corpus/urdf_1000", "indices 0000..0999"),
    ("corpus/urdf_12", "indices 0000..0999"),
    (f"corpus/urdf_{min(corpus.URDF_EXCLUDED):04d}", "is excluded"),
])
def test_bad_corpus_names_are_refused_with_the_reason(name, message):
    with pytest.raises(ValueError, match=message):
        make_object(name)


def test_corpus_data_validates_on_held_out_shapes():
    from flexlog.data.generate import DatagenConfig, scene_split

    config = DatagenConfig(split="corpus", val_every=5)
    assert [scene_split(config, s) for s in range(6)] == ["corpus_val"] + ["corpus"] * 4 + ["corpus_val"]
    assert scene_split(DatagenConfig(), 0) == "seen"
    with pytest.raises(ValueError, match="held out for evaluation"):
        DatagenConfig(split="novel")
    with pytest.raises(ValueError, match="training data"):
        DatagenConfig(split="corpus_val")


def test_a_missing_data_package_says_what_to_install():
    from station.objects.data_packages import package_folder

    with pytest.raises(corpus.CorpusError, match=r"pip install no-such-package==1\.0"):
        package_folder("no_such_package_xyz", "data", "no-such-package==1.0", corpus.CorpusError)
    with pytest.raises(corpus.CorpusError, match="has no missing_folder folder"):
        package_folder("pybullet_data", "missing_folder", corpus.PYBULLET, corpus.CorpusError)


def test_smaller_corpora_are_nested_subsets_drawn_by_the_data():
    from flexlog.data.generate import DatagenConfig, scenario_for

    small, large = corpus.corpus_subset(50), corpus.corpus_subset(400)
    assert len(set(small)) == 50 and small == large[:50]
    assert {corpus.parse_name(n)[0] for n in large} >= {"urdf", "box", "superquadric", "revolved"}
    config = DatagenConfig(split="corpus", corpus_shapes=50)
    drawn = [n for s in range(1, 10) for n in scenario_for(config, s).objects.names]
    assert len(drawn) == 9 * config.objects and set(drawn) <= set(small)
    assert scenario_for(config, 0).objects.names == []  # validation scenes keep all of corpus_val
    assert scenario_for(config, 3).objects.names == scenario_for(config, 3).objects.names
    assert scenario_for(DatagenConfig(split="corpus"), 3).objects.names == []
    with pytest.raises(corpus.CorpusError, match="subset size"):
        corpus.corpus_subset(10_000)
    with pytest.raises(ValueError, match="split 'corpus' only"):
        DatagenConfig(corpus_shapes=50)
