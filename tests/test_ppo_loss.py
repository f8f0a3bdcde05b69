"""ppo.ppo_loss against a batch computed by hand: every test that reduces a BNN script to PPO compares
with this function, so it is pinned here on its own. Four transitions: one ratio clipped above with a
positive advantage, one clipped below with a negative advantage, one inside the clip range, and one
outside it on the side the pessimistic minimum keeps; two value predictions moved past the clip."""

import dataclasses
import math

import pytest
import torch

import ppo


class FixedAgent:
    """Stands in for ppo.Agent: returns given log-probabilities, entropies and values."""

    def __init__(self, newlogprob, entropy, newvalue):
        self.newlogprob, self.entropy, self.newvalue = newlogprob, entropy, newvalue

    def get_action_and_value(self, obs, action=None):
        return action, self.newlogprob, self.entropy, self.newvalue[:, None]


RATIO = [1.5, 0.5, 1.1, 0.7]
ADVANTAGES = [1.0, -2.0, 0.5, 3.0]
OLD_VALUES = [0.0, 1.0, 2.0, -1.0]
NEW_VALUES = [0.5, 0.9, 2.1, -1.5]
RETURNS = [1.0, 0.0, 2.05, -2.0]
ENTROPY = [0.6, 0.7, 0.5, 0.2]


def batch():
    logprobs = torch.tensor([-1.0, -0.5, -2.0, -0.3], dtype=torch.float64)
    newlogprob = (logprobs + torch.tensor(RATIO, dtype=torch.float64).log()).requires_grad_(True)
    newvalue = torch.tensor(NEW_VALUES, dtype=torch.float64, requires_grad=True)
    agent = FixedAgent(newlogprob, torch.tensor(ENTROPY, dtype=torch.float64), newvalue)
    data = (
        torch.zeros(4, 1),
        torch.zeros(4),
        logprobs,
        torch.tensor(ADVANTAGES, dtype=torch.float64),
        torch.tensor(RETURNS, dtype=torch.float64),
        torch.tensor(OLD_VALUES, dtype=torch.float64),
    )
    return agent, data, newlogprob, newvalue


def args(**overrides):
    fields = dict(advantage="gae", clip_coef=0.2, norm_adv=False, clip_vloss=True, ent_coef=0.01, vf_coef=0.5)
    return dataclasses.replace(ppo.Args(), **{**fields, **overrides})


def test_ppo_loss_matches_a_hand_computed_batch_that_clips_both_sides_and_the_value_loss():
    agent, data, newlogprob, newvalue = batch()
    loss, terms, stats = ppo.ppo_loss(agent, *data, args())
    # policy: max(-A r, -A clip(r, 0.8, 1.2)) per transition
    #   r 1.5, A  1: max(-1.5, -1.2) = -1.2 (clipped above)
    #   r 0.5, A -2: max( 1.0,  1.6) =  1.6 (clipped below)
    #   r 1.1, A .5: -0.55 (inside the range)
    #   r 0.7, A  3: max(-2.1, -2.4) = -2.1 (outside, the unclipped side kept)
    assert terms["policy_loss"].item() == pytest.approx((-1.2 + 1.6 - 0.55 - 2.1) / 4, abs=1e-12)
    # value: 0.5 max((v - R)^2, (v_old + clip(v - v_old, -0.2, 0.2) - R)^2)
    #   v 0.5 (old 0, R 1): max(0.25, (0.2 - 1)^2 = 0.64) = 0.64
    #   v 0.9 (old 1, R 0): 0.81 either way
    #   v 2.1 (old 2, R 2.05): 0.0025 either way
    #   v -1.5 (old -1, R -2): max(0.25, (-1.2 + 2)^2 = 0.64) = 0.64
    assert terms["value_loss"].item() == pytest.approx(0.5 * (0.64 + 0.81 + 0.0025 + 0.64) / 4, abs=1e-12)
    assert terms["entropy"].item() == pytest.approx(0.5, abs=1e-12)
    assert loss.item() == pytest.approx(-0.5625 - 0.01 * 0.5 + 0.5 * 0.2615625, abs=1e-12)
    assert stats["clipfrac"].item() == pytest.approx(0.75)
    assert stats["approx_kl"].item() == pytest.approx(sum((r - 1) - math.log(r) for r in RATIO) / 4, abs=1e-12)
    assert stats["old_approx_kl"].item() == pytest.approx(-sum(math.log(r) for r in RATIO) / 4, abs=1e-12)
    # gradients: a clipped branch passes none; -A r / 4 on log-prob where unclipped
    grad_logprob, grad_value = torch.autograd.grad(loss, [newlogprob, newvalue])
    torch.testing.assert_close(grad_logprob, torch.tensor([0.0, 0.0, -0.5 * 1.1 / 4, -3.0 * 0.7 / 4], dtype=torch.float64))
    # 0.5 (vf) * 0.5 * 2 (v - R) / 4 where the unclipped error counts, 0 where the clipped one wins
    torch.testing.assert_close(grad_value, torch.tensor([0.0, 0.5 * 0.9 / 4, 0.5 * 0.05 / 4, 0.0], dtype=torch.float64))


def test_ppo_loss_without_value_clipping_and_with_normalised_advantages():
    agent, data, _, _ = batch()
    _, terms, _ = ppo.ppo_loss(agent, *data, args(clip_vloss=False))
    assert terms["value_loss"].item() == pytest.approx(0.5 * (0.25 + 0.81 + 0.0025 + 0.25) / 4, abs=1e-12)
    _, terms, _ = ppo.ppo_loss(agent, *data, args(norm_adv=True))
    a = torch.tensor(ADVANTAGES, dtype=torch.float64)
    a = (a - a.mean()) / (a.std() + 1e-8)  # the sample std (n - 1)
    r = torch.tensor(RATIO, dtype=torch.float64)
    expected = torch.max(-a * r, -a * r.clamp(0.8, 1.2)).mean()
    assert terms["policy_loss"].item() == pytest.approx(expected.item(), abs=1e-12)
    assert a[1].item() == pytest.approx((-2.0 - 0.625) / 2.0565, abs=1e-4)  # mean 0.625, sample std 2.0565
