"""The node's parameter table as a typed, validated dataclass (no ROS needed)."""

import dataclasses

import pytest

from jointfusion_ros.ros.params import PARAMS, NodeParams, coerce, help_text, unknown_names, validate


def test_the_table_is_one_typed_dataclass_with_its_defaults():
    params = validate({})
    assert isinstance(params, NodeParams) and params == NodeParams()
    assert [p.name for p in PARAMS] == [f.name for f in dataclasses.fields(NodeParams)]
    assert params.voxel_size_m == 0.01 and params.map_origin_m == (0.0, 0.0, 0.0)
    assert params.mapper_config().map.origin_m == (0.0, 0.0, 0.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.voxel_size_m = 0.02  # type: ignore[misc]
    assert "map_origin_m" in help_text()


def test_values_are_coerced_and_checked():
    import array

    params = validate(coerce({"voxel_size_m": 1, "truncation_m": 4, "map_origin_m": array.array("q", [500_000, -20, 3]),
                              "queue_policy": "all"}))
    assert params.voxel_size_m == 1.0 and isinstance(params.voxel_size_m, float)
    assert params.map_origin_m == (500_000.0, -20.0, 3.0)
    assert params.mapper_config().map.origin_m == (500_000.0, -20.0, 3.0)
    blend = validate(coerce({"classic_blend": 1, "classic_blend_layer": "shared"})).mapper_config().integrator
    assert blend.classic_blend == 1.0 and blend.classic_blend_layer == "shared"
    for bad, message in (({"map_origin_m": (1.0, 2.0)}, "list of 3 numbers"),
                         ({"map_origin_m": "here"}, "list of 3 numbers"),
                         ({"map_origin_m": (1.0, float("nan"), 0.0)}, "finite"),
                         ({"queue_size": 0}, "positive"), ({"input_qos": "fast"}, "one of"),
                         ({"voxel_size_m": "abc"}, "must be a float"), ({"device": "tpu"}, "cpu, cuda"),
                         ({"truncation_m": 0.001}, "truncation_m"), ({"classic_blend": -0.5}, "classic_blend"),
                         ({"classic_blend_layer": "both"}, "classic_blend_layer")):
        with pytest.raises(ValueError, match=message):
            validate(coerce(bad))
    assert unknown_names(["voxel_sise_m", "map_origin_m"]) == ["voxel_sise_m (did you mean voxel_size_m?)"]


def test_seg_scales_is_a_list_of_any_length_within_the_segmenters_limits():
    import array

    assert validate({}).seg_scales == (1.0,)
    assert validate(coerce({"seg_scales": [1, 1.5]})).seg_scales == (1.0, 1.5)
    assert validate(coerce({"seg_scales": array.array("d", [0.75, 1.0, 1.25])})).seg_scales == (0.75, 1.0, 1.25)
    for bad, message in (({"seg_scales": []}, "list of numbers"), ({"seg_scales": "1.5"}, "list of numbers"),
                         ({"seg_scales": [0.1]}, "segmentation scales"),
                         ({"seg_scales": [1.0] * 5}, "segmentation scales"),
                         ({"seg_scales": [1.0, float("inf")]}, "finite")):
        with pytest.raises(ValueError, match=message):
            validate(coerce(bad))


def test_fusion_auto_is_learned_on_cuda_and_projective_classic_on_the_cpu():
    from jointfusion_ros.ros.params import resolved_fusion

    assert NodeParams().fusion == "auto"
    assert validate({}).mapper_config().integrator.fusion == "tsdf"  # the default device is the CPU
    assert resolved_fusion("auto", "cpu") == "tsdf"
    assert resolved_fusion("auto", "cuda") == resolved_fusion("auto", "cuda:1") == "v1"
    for named in ("tsdf", "v1", "v2", "v3"):
        assert resolved_fusion(named, "cpu") == resolved_fusion(named, "cuda") == named
        assert validate({"fusion": named}).mapper_config().integrator.fusion == named
    with pytest.raises(ValueError, match="checkpoint needs fusion set"):
        validate({"checkpoint": "/data/my_v3.safetensors"})
    with pytest.raises(ValueError, match="fusion"):
        validate({"fusion": "v4"})
