"""VLearnTargetUpdate: the target critics and the old policy at their own rates."""

from __future__ import annotations

import pytest
import torch
from torchrl.objectives import SoftUpdate

from tests.conftest import make_actor, make_critic
from torchrl_vlearn.objectives import VLearnLoss, VLearnTargetUpdate


def make_loss() -> VLearnLoss:
    torch.manual_seed(0)
    return VLearnLoss(make_actor(), make_critic())


def ahead(loss: VLearnLoss) -> None:
    """Move the online networks one unit away from their targets."""
    with torch.no_grad():
        loss.actor_network_params.data.apply_(lambda p: p.add_(1.0))
        loss.value_network_params.data.apply_(lambda p: p.add_(1.0))


def gaps(loss: VLearnLoss) -> tuple[set[float], set[float]]:
    """The (rounded) distances of the old policy and of the target critics to theirs."""

    def gap(online, target):
        diff = online.data - target.data
        return {round(v.abs().max().item(), 6) for v in diff.values(True, True)}

    return (
        gap(loss.actor_network_params, loss.target_actor_network_params),
        gap(loss.value_network_params, loss.target_value_network_params),
    )


class TestVLearnTargetUpdate:
    def test_old_policy_and_critics_move_at_their_own_rates(self):
        loss = make_loss()
        updater = VLearnTargetUpdate(loss, tau=0.25, tau_pi=0.5)
        ahead(loss)
        updater.step()
        assert gaps(loss) == ({0.5}, {0.75})

    def test_without_tau_pi_both_move_as_soft_update_moves_them(self):
        ours, theirs = make_loss(), make_loss()
        # built before the networks move: an updater starts by copying them
        ours_update, theirs_update = VLearnTargetUpdate(ours, tau=0.1), SoftUpdate(
            theirs, tau=0.1
        )
        ahead(ours), ahead(theirs)
        ours_update.step(), theirs_update.step()
        assert gaps(ours) == gaps(theirs) == ({0.9}, {0.9})

    def test_hard_copy_every_k_steps_and_not_between(self):
        loss = make_loss()
        updater = VLearnTargetUpdate(loss, tau=0.25, hard_copy_every=3)
        for step in range(1, 7):
            ahead(loss)
            updater.step()
            old_gap, _ = gaps(loss)
            assert (old_gap == {0.0}) == (step % 3 == 0), step

    def test_step_critic_leaves_the_old_policy(self):
        loss = make_loss()
        updater = VLearnTargetUpdate(loss, tau=0.25, tau_pi=0.5)
        ahead(loss)
        updater.step_critic()
        assert gaps(loss) == ({1.0}, {0.75})

    def test_state_dict_keeps_the_copies_rhythm(self):
        loss = make_loss()
        updater = VLearnTargetUpdate(loss, hard_copy_every=3)
        updater.step(), updater.step()
        resumed = VLearnTargetUpdate(loss, hard_copy_every=3)
        resumed.load_state_dict(updater.state_dict())
        assert resumed.updates == 2

    @pytest.mark.parametrize("name", ["tau", "tau_pi"])
    @pytest.mark.parametrize("value", [0.0, -0.1, 1.5])
    def test_rates_outside_zero_one_are_refused(self, name, value):
        with pytest.raises(ValueError, match=rf"{name}={value}.*\(0, 1\]"):
            VLearnTargetUpdate(make_loss(), **{name: value})

    def test_a_rate_that_is_not_a_number_is_refused(self):
        with pytest.raises(TypeError, match="tau_pi=True"):
            VLearnTargetUpdate(make_loss(), tau_pi=True)

    @pytest.mark.parametrize("value", [-1, 2.5, True])
    def test_hard_copy_every_must_be_a_count(self, value):
        with pytest.raises((TypeError, ValueError), match=f"hard_copy_every={value}"):
            VLearnTargetUpdate(make_loss(), hard_copy_every=value)

    def test_a_hard_copy_does_not_read_the_rate(self):
        updater = VLearnTargetUpdate(make_loss(), tau_pi=0.0, hard_copy_every=3)
        assert updater.hard_copy_every == 3
