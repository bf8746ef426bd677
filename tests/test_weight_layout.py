"""The one walker every importer uses (`cronus_jax.weights.layout`): rules place and transpose tensors both ways,
and every missing, mis-shaped and unexpected entry is named, with its shapes, in one sentence."""

import numpy as np
import pytest

from cronus_jax.weights.layout import CONV, Rule, linear_rules, state_to_tree, tree_to_state

RULES = [*linear_rules("fc", ("dense",), 3, 2), Rule("conv.weight", ("conv", "kernel"), (4, 3, 2, 2), CONV),
         Rule("token", ("token",), (1, 5))]


def _state() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {"fc.weight": rng.normal(size=(3, 2)), "fc.bias": rng.normal(size=(3,)),
            "conv.weight": rng.normal(size=(4, 3, 2, 2)), "token": rng.normal(size=(1, 5))}


def test_rules_place_transpose_and_invert():
    state = _state()
    tree, report = state_to_tree(state, RULES)
    assert not report
    np.testing.assert_array_equal(tree["dense"]["kernel"], state["fc.weight"].T)  # torch (out, in) -> flax (in, out)
    np.testing.assert_array_equal(tree["conv"]["kernel"], state["conv.weight"].transpose(2, 3, 1, 0))  # OIHW -> HWIO
    back, report = tree_to_state(tree, RULES)
    assert not report and set(back) == set(state)
    for key, value in state.items():
        np.testing.assert_array_equal(back[key], value)


def test_missing_mis_shaped_and_unexpected_keys_are_named_in_one_sentence():
    state = _state()
    del state["fc.bias"]
    state["token"] = np.zeros((1, 6))
    state["head.weight"] = np.zeros((10, 5))
    _, report = state_to_tree(state, RULES)
    with pytest.raises(ValueError) as info:
        report.raise_if_any("The checkpoint does not match the config")
    assert str(info.value) == ("The checkpoint does not match the config (missing keys: fc.bias (3,). "
                               "wrong shapes: token: shape (1, 6), expected (1, 5). "
                               "unexpected keys: head.weight (10, 5)).")
    _, report = state_to_tree(state, RULES, allow_unused=("head.",))
    assert not report.unexpected


def test_export_names_parameters_by_path_with_the_trees_shapes():
    tree, _ = state_to_tree(_state(), RULES)
    del tree["dense"]["bias"]
    tree["dense"]["kernel"] = np.zeros((3, 2))  # the torch orientation, not flax's (2, 3)
    tree["extra"] = {"kernel": np.zeros((2, 2))}
    _, report = tree_to_state(tree, RULES)
    assert report.sentence("The parameters do not match the config") == (
        "The parameters do not match the config (missing keys: dense/bias (3,). "
        "wrong shapes: dense/kernel: shape (3, 2), expected (2, 3). unexpected keys: extra/kernel (2, 2)).")
