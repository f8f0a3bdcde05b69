"""The paper's figures as data: each claim is a grid of arms (a script and its flags) x envs x
seeds x steps, the sentence of the paper it tests, and the comparisons that decide it.

A budget fixes the seeds, the steps and which envs of a claim run:

- `paper`: the paper's steps (its figures run CartPole, Acrobot and MuJoCo curves to several
  million steps; Figure 9 is read "within 2e6 steps"), 10 seeds (the paper ran one, seed 12);
- `long`: the classic envs to 3M steps (Figure 9 to its 2M), Hopper-v4 alone of the MuJoCo envs to
  1M, 3 seeds: tens of core-hours a claim, where Figure 5's "after 2e6 steps" can be read;
- `local`: what fits a 2-core machine in a few hours per claim (classic control 100k steps,
  5 seeds; Hopper only of the MuJoCo envs, 300k steps, 3 seeds; the ablation and the
  sensitivity 3 seeds);
- `smoke`: seconds; the first env only, one seed, 512 steps of 128-step rollouts, what the tests run.

A comparison is decided by the probability of improvement P(X > Y) across seeds and its 95 %
stratified bootstrap interval (benchmark/stats.py), on a statistic of each seed's curve (`Stat`):
`final` (the mean return of the last 20 training episodes at the end), `auc` (that score averaged
over a step grid up to a step: how fast it learns), `windows` (the mean return of each window of
steps in a span), `lowest` (the lowest running mean of 100 episodes in a span) or a variant's
evaluation (mean over its episodes, per seed). Each statistic reads the curve up to a step, the
comparison's horizon: the step its sentence speaks of, else the paper's steps. A budget whose runs
stop before it computes the statistic on what it has but does not decide the comparison ("not
tested at the paper's horizon"). Where the paper states no steps (MuJoCo's, UNSTATED), the horizon
is the longest budget that holds the comparison's runs.

A regularised arm is its `default` variant (the values set before any tuning) and, once its tuning
study (benchmark/tune.py, at the local budget: 100k steps on CartPole-v1, 300k on Hopper-v4) is
finished, also its `tuned` variant beside it; a comparison is decided on the variant its `rests_on`
names (`with_tuned`).
"""

from dataclasses import dataclass, field, replace
from typing import Dict, Optional, Set, Tuple

from benchmark.tuned import TUNE_DIR, tuned_flags

CLASSIC = ("CartPole-v1", "Acrobot-v1")
MUJOCO = ("Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "Humanoid-v4")


# The families whose total steps the paper does not state: its MuJoCo figures give none.
UNSTATED = ("mujoco",)


def family(env_id: str) -> str:
    return "classic" if env_id in CLASSIC else "mujoco"


@dataclass(frozen=True)
class Arm:
    """One line of a figure: a script (per env family) and its flags. tunes: the label of the arm
    whose tuning study (benchmark/tune.py) gives this one its `tuned` variant, None if none does."""

    label: str
    script: Dict[str, str]  # family -> script
    flags: Tuple[str, ...] = ()
    base_flag: bool = True  # whether the script takes --base
    tunes: Optional[str] = None
    # (family, flags): where a script's defaults are already its tuned values, the values before
    # tuning, which this `default` variant passes before its own flags (a `tuned` arm has none)
    untuned: Tuple[Tuple[str, Tuple[str, ...]], ...] = ()

    @property
    def slug(self) -> str:
        return "".join(c if c.isalnum() else "-" for c in self.label).strip("-").lower()

    def script_for(self, env_id: str) -> str:
        return self.script[family(env_id)]

    def flags_for(self, env_id: str) -> Tuple[str, ...]:
        return (*dict(self.untuned).get(family(env_id), ()), *self.flags)


def _arm(label, script, *flags, tunes=None):
    return Arm(label, {"classic": script, "mujoco": script}, tuple(flags), tunes=tunes)


PPO = _arm("PPO", "ppo.py")
BNN_PPO = _arm("BNN-PPO", "bnn_kl_ppo.py", "--divergence", "none", tunes="BNN-PPO")
BNN_KL = _arm("BNN-KL-PPO", "bnn_kl_ppo.py", "--divergence", "kl", tunes="BNN-KL-PPO")
BNN_W = _arm("BNN-W-PPO", "bnn_kl_ppo.py", "--divergence", "w2", tunes="BNN-W-PPO")
FBNN_KL = _arm("fBNN-KL-PPO", "fbnn_kl_ppo.py", tunes="fBNN-KL-PPO")
FWVPO_SCRIPTS = {"classic": "fwvpo_ppo.py", "mujoco": "fwvpo_continuous.py"}
# fwvpo_continuous.py's defaults are Hopper-v4's tuned values; these were its defaults before (and
# are still fwvpo_ppo.py's), the runs of MuJoCo's `default` FWVPO were made with them.
FWVPO_UNTUNED = ("--alpha-old", "0.1", "--alpha-prior", "0.01", "--alpha-marginal", "0.1", "--learning-rate-sigma", "0.003")


def fwvpo(label="FWVPO", *flags, tunes=None):
    return Arm(label, FWVPO_SCRIPTS, tuple(flags), tunes=tunes, untuned=(("mujoco", FWVPO_UNTUNED),))


FWVPO = fwvpo(tunes="FWVPO")
GMM_TOY = Arm("KL and W1 from two starts", {"classic": "gmm_toy.py", "mujoco": "gmm_toy.py"}, (), base_flag=False)


@dataclass(frozen=True)
class Stat:
    """What a comparison reads of each seed's run. kind: `final`, `auc` (over [0, end]), `windows`
    (the mean of each `window` steps in [start, end): one value per window), `lowest` (the lowest
    running mean of `episodes` episodes among those ending in [start, end)) or `variants`. end
    None: the run's end, whose horizon is the paper's steps."""

    kind: str
    start: int = 0
    end: Optional[int] = None
    window: int = 500_000
    episodes: int = 100

    def describe(self) -> str:
        span = f"{_steps(self.start)}–{_steps(self.end)}" if self.end else ""
        return {
            "final": "final",
            "auc": f"auc over 0–{_steps(self.end)}" if self.end else "auc",
            "windows": f"each {_steps(self.window)} window's mean, {span}",
            "lowest": f"lowest {self.episodes}-episode running mean, {span}",
            "variants": "eval",
            "original": "eval on the original env",
        }[self.kind]


def _steps(n: Optional[int]) -> str:
    if n is None:
        return "the end"
    return f"{n / 1e6:g}M" if n >= 1_000_000 else f"{n / 1e3:g}k"


FINAL = Stat("final")
AUC_500K = Stat("auc", end=500_000)  # "convergence rate": how much is learnt by 500k, long before any horizon
VARIANTS = Stat("variants")
ORIGINAL = Stat("original")  # a variants claim's arm on the original env, set against each of its variants
# Figure 5's "unstable after 2e6 steps", against the level reached in the first 1M: its window from
# 0 is left out, as it is the learning itself.
EARLY_WINDOWS = Stat("windows", 500_000, 1_000_000)
LATE_WINDOWS = Stat("windows", 2_000_000, 3_000_000)
EARLY_LOWEST = Stat("lowest", 500_000, 1_000_000)
LATE_LOWEST = Stat("lowest", 2_000_000, 3_000_000)
_STATS = {"final": FINAL, "auc": AUC_500K, "variants": VARIANTS}


@dataclass(frozen=True)
class Test:
    """A comparison of arm x against arm y that the paper's sentence implies.

    kind: `greater` (x better than y), `similar` (neither much better), `not_less` (x not
    materially worse). score: x's statistic (a Stat, or `final`, `auc`, `variants`); y_score:
    y's, when another (x and y may then be one arm, its early against its late course; a side
    with one value per seed is set against each value of the other). envs: the envs it applies
    to (None: all of the claim's). decides: part of the verdict, or only reported. rests_on: where its
    arms have a `tuned` variant, `tuned` (decided on it, `default` reported), `default` (decided on
    `default`, `tuned` reported: the claims about what the method does late, which the studies' 100k
    steps do not see) or `default only` (no `tuned` copy).
    """

    x: str
    y: str
    kind: str = "greater"
    score: object = "final"
    envs: Optional[Tuple[str, ...]] = None
    decides: bool = True
    says: str = ""
    y_score: Optional[Stat] = None
    rests_on: str = "tuned"

    @property
    def x_stat(self) -> Stat:
        return _STATS[self.score] if isinstance(self.score, str) else self.score

    @property
    def y_stat(self) -> Stat:
        return self.y_score or self.x_stat

    def describe(self) -> str:
        x, y = self.x_stat.describe(), self.y_stat.describe()
        return x if x == y else f"{x} against {y}"

    def horizon(self, claim: str, env_id: str) -> Optional[int]:
        """The step the sentence speaks of: the statistics' last step, else the paper's steps; None
        where the paper states no steps for the env (the longest budget stored then decides)."""
        if family(env_id) in UNSTATED and any(s.end is None for s in (self.x_stat, self.y_stat)):
            return None
        paper = BUDGETS["paper"].steps_for(claim, env_id)
        return max(s.end or paper for s in (self.x_stat, self.y_stat))


@dataclass(frozen=True)
class Panel:
    title: str
    arms: Tuple[str, ...]  # labels; empty: every arm
    env: Optional[str] = None  # None: one panel per env


@dataclass(frozen=True)
class Claim:
    name: str
    figure: str
    statement: str  # the paper's words
    kind: str  # curves | variants | toy
    envs: Tuple[str, ...]
    arms: Tuple[Arm, ...]
    flags: Tuple[str, ...] = ()  # common to every run
    tests: Tuple[Test, ...] = ()
    panels: Tuple[Panel, ...] = ()
    runs_from: Optional[str] = None  # a variants claim reads the eval.json of this claim's runs
    local_envs: Optional[Tuple[str, ...]] = None  # envs of the local budget (None: all)
    compares_ppo: bool = True
    limits: str = ""  # what the estimators its arms rest on cannot see at the sizes used (benchmark/estimator_limits.py)

    def arm(self, label: str) -> Arm:
        return next(a for a in self.arms if a.label == label)


@dataclass(frozen=True)
class Budget:
    name: str
    seeds: Dict[str, Tuple[int, ...]]  # "default", per-claim overrides and per-arm ones ("claim:arm")
    steps: Dict[str, int]  # family, or "claim:family"
    flags: Tuple[str, ...] = ()  # added to every training run
    script_flags: Dict[str, Tuple[str, ...]] = field(default_factory=dict)
    claim_flags: Dict[str, Tuple[str, ...]] = field(default_factory=dict)  # last, so they win
    toy_flags: Tuple[str, ...] = ()
    first_env_only: bool = False
    reduced_envs: bool = False  # a claim's `local_envs` only
    window: int = 20  # training episodes averaged into a score
    grid: int = 20  # fixed steps at which curves are compared
    reps: int = 10000  # bootstrap resamples
    note: str = ""

    def seeds_for(self, claim: str, arm: Optional[str] = None) -> Tuple[int, ...]:
        """The seeds of a claim's runs at this budget, or of one arm's where the budget gives that arm its own."""
        return self.seeds.get(f"{claim}:{arm}", self.seeds.get(claim, self.seeds["default"]))

    def all_seeds(self) -> Set[int]:
        """Every seed any run of this budget trains with."""
        return {s for seeds in self.seeds.values() for s in seeds}

    def steps_for(self, claim: str, env_id: str) -> int:
        return self.steps.get(f"{claim}:{family(env_id)}", self.steps[family(env_id)])


VARIANTS_FLAGS = ("--save-model", "--eval-variants")
NOISE = ("--paper-obs-noise",)

LATE_PRIOR = "(reported) FWVPO against no prior after 2e6 steps"
LATE_BNN = "(reported) BNN-PPO against PPO after 2e6 steps"
UNSTABLE = "the PPO quickly converged [...] but became unstable along the training after 2e6 steps"
LATE_TESTS = (
    Test("PPO", "PPO", score=EARLY_WINDOWS, y_score=LATE_WINDOWS, says=UNSTABLE),
    Test("PPO", "PPO", score=EARLY_LOWEST, y_score=LATE_LOWEST, says=UNSTABLE),
    Test(
        "FWVPO",
        "FWVPO",
        kind="not_less",
        score=LATE_WINDOWS,
        y_score=EARLY_WINDOWS,
        decides=False,
        says="(reported) FWVPO after 2e6 steps against its own first 1M",
        rests_on="default",
    ),
    Test(
        "FWVPO",
        "PPO",
        score=LATE_WINDOWS,
        decides=False,
        says="(reported) FWVPO against PPO after 2e6 steps",
        rests_on="default",
    ),
    # does a Bayesian actor alone, with no regulariser, keep PPO from declining?
    *(Test("BNN-PPO", "PPO", score=s, decides=False, says=LATE_BNN, rests_on="default") for s in (LATE_WINDOWS, LATE_LOWEST)),
)

# What keeps FWVPO's level after 2e6 steps where PPO declines: FWVPO's network with its three terms off,
# σ frozen at its initial value (weight noise alone) or learnt at its default rate (a learned posterior
# alone), set beside PPO, each other, FWVPO, and the paper's functional-KL and parametric-W arms. None is
# tuned: each runs the script's defaults under base paper with these flags.
NO_TERMS = ("--alpha-old", "0", "--alpha-prior", "0", "--alpha-marginal", "0")
FIXED_NOISE = fwvpo("fixed weight noise (all alphas 0, lr-sigma 0)", *NO_TERMS, "--learning-rate-sigma", "0")
LEARNED_SIGMA = fwvpo("learned sigma, no regulariser (all alphas 0)", *NO_TERMS)
MECHANISM = "(mechanism) "
MECHANISM_QUESTIONS = (
    (FIXED_NOISE.label, "PPO", "does weight noise alone keep the late level?"),
    (LEARNED_SIGMA.label, FIXED_NOISE.label, "does learning sigma add to fixed weight noise?"),
    ("FWVPO", LEARNED_SIGMA.label, "do the W terms add to a learned sigma?"),
    ("FWVPO", FIXED_NOISE.label, "do a learned sigma and the W terms together add to fixed weight noise?"),
    ("FWVPO", "fBNN-KL-PPO", "functional W against functional KL"),
    ("FWVPO", "BNN-W-PPO", "functional against parametric W"),
)
MECHANISM_TESTS = tuple(
    Test(x, y, score=s, decides=False, says=MECHANISM + q, rests_on="default only")
    for x, y, q in MECHANISM_QUESTIONS
    for s in (LATE_WINDOWS, LATE_LOWEST)
)
# learning.py's tags for the long runs of those arms (PPO's and FWVPO's stored ones, fixed weight noise's the
# one started first)
LONG_TAGS = {
    "PPO": "paper3m",
    "FWVPO": "paper3m",
    FIXED_NOISE.label: "ctrl_fixednoise3m",
    LEARNED_SIGMA.label: "ctrl_learnedsigma3m",
    "BNN-W-PPO": "bnnw3m",
    "fBNN-KL-PPO": "fbnnkl3m",
}
# The mechanism question asks seeds 4 and 5 of PPO and FWVPO too (the long budget's fig5 seeds of those two
# arms): learning.py's tag for those seeds, since their seeds 1-3 ran under LONG_TAGS'.
EXTRA_TAGS = {"PPO": "paper3m_s45", "FWVPO": "paper3m_s45"}
LEARNING_TESTS_CLASSIC = (
    Test("PPO", "BNN-PPO", score="auc", says="BNN-PPO had a slow convergence rate compared with PPO"),
    Test("BNN-W-PPO", "BNN-PPO", says="BNN-W-PPO was better than both of them"),
    Test("BNN-W-PPO", "PPO", says="BNN-W-PPO was better than both of them"),
    *(
        Test(f, b, says="the functional BNN-based algorithms better than all parametric BNN-based ones")
        for f in ("fBNN-KL-PPO", "FWVPO")
        for b in ("BNN-PPO", "BNN-KL-PPO", "BNN-W-PPO")
    ),
    Test("FWVPO", "fBNN-KL-PPO", says="fBNN-W-PPO was slightly better than fBNN-KL-PPO"),
    Test("FWVPO", "PPO", decides=False, says="(reported) FWVPO against PPO"),
)
LEARNING_TESTS_MUJOCO = (
    Test(
        "BNN-PPO",
        "PPO",
        kind="not_less",
        score="auc",
        says="in MuJoCo the convergence rate [of BNN-PPO] is not worse than PPO",
    ),
    *LEARNING_TESTS_CLASSIC[1:],
)
ALL_SIX = (PPO, BNN_PPO, BNN_KL, BNN_W, FBNN_KL, FWVPO)

SENSITIVITY = {
    "measurement size": ("--measurement-size", (32, 64, 128, 256, 512)),
    "BNN layers": ("--bnn-layers", (1, 2, 3)),
    "function samples": ("--num-function-samples", (2, 5, 10, 20)),
}


def _sens_arms():
    arms = []
    for title, (flag, values) in SENSITIVITY.items():
        for v in values:
            arms.append(fwvpo(f"{title} {v}", flag, str(v)))
    return tuple(arms)


def _sens_tests():
    ms = lambda v: f"measurement size {v}"  # noqa: E731
    tests = [Test(ms(a), ms(b), says="256 and 512 were better than 32 and 64") for a in (256, 512) for b in (32, 64)]
    tests.append(Test(ms(256), ms(512), kind="similar", says="not much difference between 256 and 512"))
    tests += [
        Test("BNN layers 3", "BNN layers 1", says="the three-layer one was better"),
        Test("BNN layers 1", "BNN layers 2", says="one and three layers better than the other options"),
        Test("BNN layers 3", "BNN layers 2", says="one and three layers better than the other options"),
    ]
    tests += [
        Test("function samples 10", f"function samples {v}", says="10 is the best among all options") for v in (2, 5, 20)
    ]
    return tuple(tests)


# Measured by benchmark/estimator_limits.py (benchmark/results/estimator_limits.json; docs/implementation.md).
W_LIMITS = (
    "FWVPO's W estimates see a shift in q's mean function on S (0.5 a state, within 4 % after one iteration of "
    "critic steps) but hardly a change in its spread (a 20 % change comes out 94-99 % low; a spread of 0.25 against "
    "the prior's 1 97-100 % low unless the draws are correlated across S), and are blind to which output is which: "
    "its W terms regularise mainly the mean of each output's values on S."
)
SSGE_LIMITS = (
    "fBNN-KL-PPO's SSGE score on the GP prior's covariance is nearly orthogonal to the exact score (cosine 0.01-0.03, "
    "its norm 0.2-2 % of the exact one) at every |S| its geometric draw gives (35-256): its functional KL's gradient "
    "is then its prior half alone."
)
MEASUREMENT_LIMITS = (
    " At |S| = 1024 (--measurement-size 512) the critic sees no change in spread of values independent across states."
)

DEFAULT_CLAIMS: Dict[str, Claim] = {
    c.name: c
    for c in [
        Claim(
            "fig1",
            "Figure 1",
            "KL divergence is sensitive to the initialization [...] the results from Wasserstein distance are the "
            "same under different initializations; Wasserstein could jump out of the local optimum and move close "
            "to the global optimal mode (appendix A).",
            "toy",
            ("toy",),
            (GMM_TOY,),
            compares_ppo=False,
        ),
        Claim(
            "fig5",
            "Figure 5",
            "the PPO quickly converged after a small number of steps but became unstable along the training after 2e6 "
            "steps [...] Compared with PPO, BNN-PPO had a slow convergence rate [...] BNN-W-PPO was better than both of them [...] "
            "Two functional BNN-based algorithms achieved better performances than all parametric BNN-based ones, "
            "where fBNN-W-PPO was slightly better than fBNN-KL-PPO (Section 5.2, CartPole).",
            "curves",
            ("CartPole-v1",),
            (*ALL_SIX, FIXED_NOISE, LEARNED_SIGMA),
            VARIANTS_FLAGS,
            LATE_TESTS + LEARNING_TESTS_CLASSIC + MECHANISM_TESTS,
            (Panel("CartPole-v1", ()),),
            limits=f"{W_LIMITS} {SSGE_LIMITS}",
        ),
        Claim(
            "fig2",
            "Figure 2",
            "In the more complex MuJoCo environments, the convergence rate [of BNN-PPO] is not worse than PPO [...] "
            "BNN-W-PPO was better than both of them [...] Two functional BNN-based algorithms achieved better "
            "performances than all parametric BNN-based ones (Section 5.2).",
            "curves",
            MUJOCO,
            ALL_SIX,
            VARIANTS_FLAGS,
            LEARNING_TESTS_MUJOCO,
            local_envs=("Hopper-v4",),
            limits=f"{W_LIMITS} {SSGE_LIMITS}",
        ),
        Claim(
            "fig6",
            "Figure 6",
            "the rewards from PPO dramatically dropped [with the noise ...] It not only converged to a higher reward "
            "than PPO but also obtained a faster convergence rate on Acrobot and a comparable rate on CartPole "
            "(Section 5.3).",
            "curves",
            CLASSIC,
            (PPO, FWVPO),
            NOISE,
            (
                Test("FWVPO", "PPO", says="FWVPO converged to a higher reward than PPO with noise"),
                Test("FWVPO", "PPO", score="auc", envs=("Acrobot-v1",), says="a faster convergence rate on Acrobot"),
                Test("FWVPO", "PPO", kind="similar", score="auc", envs=("CartPole-v1",), says="a comparable rate on CartPole"),
            ),
            limits=W_LIMITS,
        ),
        Claim(
            "fig3",
            "Figure 3",
            "On MuJoCo environments, we can also observe that our FWVPO could obtain consistently higher rewards when "
            "facing the same noises as PPO in all four environments (Section 5.3).",
            "curves",
            MUJOCO,
            (PPO, FWVPO),
            NOISE,
            (Test("FWVPO", "PPO", says="FWVPO consistently higher rewards than PPO with noise"),),
            local_envs=("Hopper-v4",),
            limits=W_LIMITS,
        ),
        Claim(
            "fig7",
            "Figure 7",
            "the rewards from PPO dramatically dropped from 500 (original environment) to around 300 starting from "
            "the first variation [...] our FWVPO was still very stable and obtained high rewards in variated "
            "environments (Section 5.4; the models of Figure 5).",
            "variants",
            ("CartPole-v1",),
            (PPO, FWVPO),
            VARIANTS_FLAGS,
            (
                Test("FWVPO", "PPO", score="variants", says="FWVPO higher than PPO on the variants", rests_on="default"),
                # its own half, on FWVPO alone: each variant against its original env
                Test(
                    "FWVPO",
                    "FWVPO",
                    kind="not_less",
                    score=VARIANTS,
                    y_score=ORIGINAL,
                    says="FWVPO was still very stable and obtained high rewards in variated environments",
                    rests_on="default",
                ),
            ),
            runs_from="fig5",
            limits=W_LIMITS,
        ),
        Claim(
            "fig4",
            "Figure 4",
            "FWVPO consistently outperformed PPO on all four environments in terms of all variants (Section 5.4; the "
            "models of Figure 2).",
            "variants",
            MUJOCO,
            (PPO, FWVPO),
            VARIANTS_FLAGS,
            (Test("FWVPO", "PPO", score="variants", says="FWVPO higher than PPO on every variant"),),
            runs_from="fig2",
            local_envs=("Hopper-v4",),
            limits=W_LIMITS,
        ),
        Claim(
            "fig8",
            "Figure 8",
            "removing distance with the old posterior or distance between marginal distributions decreased the "
            "performance and the importance of distance with the old posterior was slightly higher than the "
            "marginal one [...] removing distance with prior did not decrease but slightly improved the performance "
            "(Section 5.5; the paper's text does not name the env: CartPole here).",
            "curves",
            ("CartPole-v1",),
            (
                FWVPO,
                fwvpo("no old posterior (alpha-old 0)", "--alpha-old", "0", tunes="FWVPO"),
                fwvpo("no prior (alpha-prior 0)", "--alpha-prior", "0", tunes="FWVPO"),
                fwvpo("no marginal (alpha-marginal 0)", "--alpha-marginal", "0", tunes="FWVPO"),
            ),
            (),
            # the ablation is read at FWVPO's horizon, on the arms whose terms act (`default`)
            tuple(
                replace(t, rests_on="default")
                for t in (
                    Test(
                        "FWVPO", "no old posterior (alpha-old 0)", says="removing the old posterior decreased the performance"
                    ),
                    Test(
                        "FWVPO", "no marginal (alpha-marginal 0)", says="removing the marginal term decreased the performance"
                    ),
                    Test(
                        "no marginal (alpha-marginal 0)",
                        "no old posterior (alpha-old 0)",
                        says="the old posterior slightly more important than the marginal",
                    ),
                    Test("no prior (alpha-prior 0)", "FWVPO", says="removing the prior slightly improved the performance"),
                    # Whether FWVPO's level after 2e6 steps, where PPO declines (fig5), comes from its prior term.
                    *(
                        Test("FWVPO", "no prior (alpha-prior 0)", score=s, decides=False, says=LATE_PRIOR)
                        for s in (LATE_WINDOWS, LATE_LOWEST)
                    ),
                )
            ),
            compares_ppo=False,
            limits=W_LIMITS,
        ),
        Claim(
            "fig9",
            "Figure 9",
            "256 and 512 were better than 32 and 64, while there is not much difference between 256 and 512 [...] "
            "the performance of one and three layers was better than the other options within 2e6 steps [...] the "
            "three-layer one was better [...] 10 is the best among all options [function samples] (appendix H; "
            "the env is not named: CartPole here; the options of 9c are not given: 2, 5, 10, 20 here).",
            "curves",
            ("CartPole-v1",),
            _sens_arms(),
            (),
            _sens_tests(),
            tuple(Panel(t, tuple(f"{t} {v}" for v in vals)) for t, (_, vals) in SENSITIVITY.items()),
            compares_ppo=False,
            limits=W_LIMITS + MEASUREMENT_LIMITS,
        ),
    ]
}

# The `tuned` variants (issue 26). An arm whose `tunes` names a regularised arm keeps today's values
# as its `default` variant and, once that arm's tuning study is finished, gets a second arm beside
# it, the same flags with the study's choice after the arm's own and before its ablation (the last
# flag given wins: "no prior (alpha-prior 0) (tuned)" is the tuned FWVPO without its prior term).
# Every comparison naming such an arm is then made twice: on `tuned`, which decides, and on
# `default`, reported only; or, for what the method does late (fig5 after 2e6 steps, fig7, fig8),
# the other way round, as a study of 100k steps does not see it. The study is the local budget's on the claim's family: CartPole-v1 for
# classic control, Hopper-v4 for MuJoCo, under base paper (also read for base cleanrl's runs).
# fig9 is FWVPO's sensitivity to its other flags, at the values the rest of the paper uses: it
# stays on `default`.
TUNED = " (tuned)"
UNTUNED = ("fig9",)
TUNED_ARMS = ("BNN-PPO", "BNN-KL-PPO", "BNN-W-PPO", "fBNN-KL-PPO", "FWVPO")
TUNING_ENV = {"classic": "CartPole-v1", "mujoco": "Hopper-v4"}
_BASE_ARMS = {a.label: a for a in (BNN_PPO, BNN_KL, BNN_W, FBNN_KL, FWVPO)}


def tuning_env(claim: Claim) -> str:
    return TUNING_ENV[family(claim.envs[0])]


def tune_command(arm_label: str, env_id: str) -> str:
    env = "" if env_id == "CartPole-v1" else f" --env-id {env_id}"
    return f"python benchmark/tune.py {arm_label}{env} --budget local"


def tuned_arm(arm: Arm, flags: Tuple[str, ...]) -> Arm:
    base = _BASE_ARMS[arm.tunes]
    assert arm.flags[: len(base.flags)] == base.flags, arm.label
    own = arm.flags[len(base.flags) :]
    return Arm(arm.label + TUNED, arm.script, (*base.flags, *flags, *own), arm.base_flag, arm.tunes)


def with_tuned(claim: Claim, tune_dir: Optional[str] = None) -> Claim:
    """The claim with a `tuned` arm beside each arm whose study is finished, and each comparison
    naming one made on both variants, decided on the one its `rests_on` says; the claim itself where
    no study is finished."""
    if claim.kind == "toy" or claim.name in UNTUNED:
        return claim
    env_id = tuning_env(claim)
    found = {}
    for a in claim.arms:
        if a.tunes and (flags := tuned_flags(a.tunes, env_id, results_dir=tune_dir or TUNE_DIR)):
            found[a.label] = tuned_arm(a, flags)
    if not found:
        return claim
    arms = tuple(x for a in claim.arms for x in (a, *((found[a.label],) if a.label in found else ())))
    tests = []
    for t in claim.tests:
        if (t.x in found or t.y in found) and t.rests_on != "default only":
            x, y = (found[t.x].label if t.x in found else t.x), (found[t.y].label if t.y in found else t.y)
            on_tuned = replace(t, x=x, y=y)
            if t.rests_on == "tuned":
                tests += [replace(t, decides=False), on_tuned]
            else:
                tests += [t, replace(on_tuned, decides=False)]
        else:
            tests.append(t)
    panels = tuple(
        replace(p, arms=tuple(x for a in p.arms for x in (a, *((found[a].label,) if a in found else ()))))
        for p in claim.panels
    )
    return replace(claim, arms=arms, tests=tuple(tests), panels=panels)


def claims_tuned_by(arm_label: str, env_id: str) -> Tuple[str, ...]:
    """The claims whose `tuned` variants that study would give."""
    return tuple(
        c.name
        for c in DEFAULT_CLAIMS.values()
        if c.kind != "toy" and c.name not in UNTUNED and tuning_env(c) == env_id and any(a.tunes == arm_label for a in c.arms)
    )


def build_claims(tune_dir: Optional[str] = None) -> Dict[str, Claim]:
    """The claims, with the `tuned` variants of the studies finished under tune_dir (default
    benchmark/results/tune)."""
    return {name: with_tuned(c, tune_dir) for name, c in DEFAULT_CLAIMS.items()}


CLAIMS: Dict[str, Claim] = build_claims()

SMOKE_TRAIN = ("--num-steps", "128", "--update-epochs", "2", "--eval-episodes", "1")

BUDGETS: Dict[str, Budget] = {
    b.name: b
    for b in [
        Budget(
            "paper",
            {"default": tuple(range(1, 11))},
            {"classic": 3_000_000, "mujoco": 3_000_000, "fig9:classic": 2_000_000, "fig9:mujoco": 2_000_000},
            note="the paper's steps (its curves run to several million steps; Figure 9 within 2e6), 10 seeds; "
            "hundreds of CPU-hours: run it on a Ray cluster",
        ),
        Budget(
            "long",
            {"default": (1, 2, 3), **{f"fig5:{arm}": (1, 2, 3, 4, 5) for arm in EXTRA_TAGS}},
            {"classic": 3_000_000, "mujoco": 1_000_000, "fig9:classic": 2_000_000},
            reduced_envs=True,
            note="the classic envs to 3M steps (fig9 to its 2M), Hopper-v4 only of the MuJoCo envs to 1M, 3 seeds "
            "(fig5's PPO and FWVPO 5); "
            "tens of core-hours per claim (a seed of FWVPO on CartPole-v1 to 3M is about 2): run it in the "
            "background, or with --ray on a cluster; the 1M and 3M runs of benchmark/learning.py enter it by "
            "benchmark/adopt.py",
        ),
        Budget(
            "local",
            {
                "default": (1, 2, 3, 4, 5),
                "fig2": (1, 2, 3),
                "fig3": (1, 2, 3),
                "fig4": (1, 2, 3),
                "fig8": (1, 2, 3),
                "fig9": (1, 2, 3),
            },
            {"classic": 100_000, "mujoco": 300_000},
            reduced_envs=True,
            note="a few hours per claim on a 2-core machine with --jobs 2: classic control 100k steps and 5 seeds "
            "(fig8 and fig9 3 seeds), Hopper-v4 only of the MuJoCo envs at 300k steps and "
            "3 seeds; gmm_toy.py at its defaults, 5 seeds",
        ),
        Budget(
            "smoke",
            {"default": (1,)},
            {"classic": 512, "mujoco": 512},
            flags=SMOKE_TRAIN,
            script_flags={
                "fwvpo_ppo.py": ("--pool-size", "512"),
                "fwvpo_continuous.py": ("--pool-size", "512"),
                "fbnn_kl_ppo.py": ("--measurement-max", "64"),
            },
            claim_flags={"fig9": ("--num-steps", "512")},  # a rollout that holds a measurement set of 512
            toy_flags=("--steps", "10", "--critic-steps", "1", "--num-samples", "16"),
            first_env_only=True,
            window=5,
            grid=4,
            reps=200,
            note="seconds: the first env only, seed 1, 512 steps of 128-step rollouts, 2 epochs, 1 evaluation episode; "
            "it tests the machinery, not the paper",
        ),
    ]
}


def envs_of(claim: Claim, budget: Budget) -> Tuple[str, ...]:
    if budget.first_env_only:
        return claim.envs[:1]
    if budget.reduced_envs and claim.local_envs is not None:
        return claim.local_envs
    return claim.envs


# Core-hours of one run per million steps, at one torch thread on a quiet machine: CPU steps per
# second of each script beside fwvpo_ppo.py's on CartPole-v1 (benchmark/results/README.md, "Cost,
# quiet machine"), scaled so that it is the 1 core-hour per 1M steps its long runs took; then each
# divided by its whole-process speed-up since issue 42 was filed (a368f9b), measured with nothing else
# running (same README, "Issue 42 after the critics' and the rollout's trims": fwvpo_ppo.py 1.46,
# bnn_kl_ppo.py 1.72 and fbnn_kl_ppo.py 1.32 on CartPole-v1, fwvpo_continuous.py 1.08 on Hopper-v4; on
# Hopper-v4 bnn_kl_ppo.py's 1.18 from a loaded machine, fbnn_kl_ppo.py's not re-measured, ppo.py's code
# unchanged), and then by the C tanh's (same README, "The C tanh": 1.04, 1.02 and 1.07 on CartPole-v1,
# 1.00 on Hopper-v4), and then by oneDNN's products' (same README, "oneDNN's products": 0.934 of the CPU
# time for fwvpo_ppo.py and bnn_kl_ppo.py on CartPole-v1; the others' rounds straddle 1, so as they were), and then
# by tanh.c's AVX-512 build's (same README, "tanh.c for AVX-512": two runs' mean, 0.95 for bnn_kl_ppo.py and
# fwvpo_ppo.py, 0.96 for fbnn_kl_ppo.py on CartPole-v1; nothing measurable on Hopper-v4), and then by
# largest_eigh's and bmm64's (same README, "SSGE's largest eigenpairs and a C product for 64-wide layers": 0.784
# for fbnn_kl_ppo.py, 0.815 for bnn_kl_ppo.py, 0.941 for fwvpo_ppo.py on CartPole-v1; nothing measurable on Hopper-v4).
# A loaded machine takes up to twice as long.
CORE_HOURS_PER_MILLION = {
    ("classic", "ppo.py"): 0.32,
    ("classic", "bnn_kl_ppo.py"): 0.32,
    ("classic", "fbnn_kl_ppo.py"): 0.63,
    ("classic", "fwvpo_ppo.py"): 0.55,
    ("mujoco", "ppo.py"): 0.23,
    ("mujoco", "bnn_kl_ppo.py"): 0.25,
    ("mujoco", "fbnn_kl_ppo.py"): 0.31,
    ("mujoco", "fwvpo_continuous.py"): 0.30,
}


def core_hours(script: str, env_id: str, steps: int) -> float:
    """An estimate of one run's cost (0 for the toy, seconds)."""
    return CORE_HOURS_PER_MILLION.get((family(env_id), script), 0.0) * steps / 1e6
