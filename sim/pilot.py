"""A simulated human pilot holding the stylus of the ``sim`` haptic device.

The pilot flies first-person like the paper's subjects (Sec. IV): it knows the hallway's
layout from the overhead view it was shown (a route through the targets, :class:`Route`),
and at every visual update it perceives, with noise and a reaction delay, where the
vehicle is, how fast it moves, the next target, and how far the walls are (nearest wall
and the wall ahead along the intended direction, :class:`Scene`). It never sees barrier
values, the CBF's safe command or the force law. It turns that into an intended stylus
position through the (learnt) rate-control mapping and holds it with a hand modelled as a
spring-damper on the stylus; hand mass is added to the stylus mass of the simulated
device, so the rendered force physically moves the stylus (and the velocity command)
exactly as much as the hand's compliance allows.

Pipeline per visual update (every ``update_period_s`` = 40 ms, 25 Hz)::

    true state --(+ OU position noise, velocity noise; + delay tau)--> percept
    percept --(route progress, lookahead T_L |v|, speed profile v_pref/a_lat/a_dec,
               time-to-contact guard on the wall ahead, wall-avoid reflex)--> v_des
    v_des --(body frame, dead-zone + gain, known centring spring, motor noise)--> intent
    attention lapse: the intent is frozen (the hand keeps its posture) for its duration

Per device period the hand force is ``F = k (intent - x) - c x_dot + F_corr`` in the
horizontal plane (k, c: the hand's stiffness and damping, raised by co-contraction;
F_corr: the correction against a distrusted cue; see "The response to force" below) and
holds the stylus at the plane height vertically.

Where each parameter comes from (per-subject values are drawn from :class:`Population`
with a seed; the values marked *calibrated* were tuned on condition N (the base pilot)
or PRF (the response to force), see "Calibration" below; everything else comes from the
literature or the paper):

- ``reaction_s`` ~ N(0.25, 0.04) s, clipped [0.15, 0.40]: visuomotor delay of manual
  tracking, McRuer's crossover model tau_e ~ 0.2-0.35 s (McRuer & Jex 1967).
- ``lookahead_s`` ~ N(1.0, 0.15) s: preview time of steering (Land & Horwood 1995 "far
  point" ~ 1 s ahead).
- ``v_pref`` lognormal, median *calibrated* 1.20 m/s, sigma 0.15: cruise speed preference
  ("as quickly as possible, without colliding"); the only guidance in the project is the
  "mean speed ~0.5-1 m/s" note in :mod:`sim.vehicle`.
- ``a_lat`` lognormal, median 1.1 m/s^2, sigma 0.25: lateral acceleration the pilot
  accepts in a turn (sets the corner speed sqrt(a_lat / curvature)); drivers' comfortable
  lateral acceleration is ~1-2 m/s^2 at low speed, the lower end for a 2 m hallway.
- ``a_dec`` lognormal, median 1.5 m/s^2, sigma 0.2: deceleration the pilot plans with
  before a turn; the vehicle's velocity loop (tau 0.55 s) brakes at ~2.7 m/s^2 from
  1.5 m/s, so planned braking is feasible but late by the reaction delay.
- ``ttc_s`` N(0.9, 0.15) s: time-to-contact kept to the wall ahead (Lee 1976 tau;
  braking onset at tau ~ 1 s in driving).
- ``pos_noise_m`` lognormal, median *calibrated* 0.078 m, sigma 0.25, ``noise_tau_s``
  1.0 s: slowly drifting error of the perceived position in a 2 m hallway (prior: ~4 % of
  the hallway width, a Weber fraction for visual distance, Cutting & Vishton 1995);
  tripled when the motion direction is outside the camera's 90 deg field of view (flying
  sideways or backwards the pilot relies on the bottom camera).
- ``vel_noise`` 0.1 (fraction of speed) + 0.05 m/s: speed perception from optic flow
  (Weber fraction ~0.1, Snowden et al. 1998).
- ``motor_noise`` 0.08: signal-dependent motor noise, s.d. proportional to the command
  (Harris & Wolpert 1998; force variability 5-10 %, Jones et al. 2002).
- ``hand_k`` lognormal median 120 N/m, sigma 0.25; ``hand_zeta`` 0.7; ``hand_mass_kg``
  0.25 kg: endpoint stiffness of a relaxed hand-wrist holding a pen-like stylus
  (50-300 N/m, Hajian & Howe 1997; Kuchenbecker et al. 2003), damping ratio of the arm
  ~0.5-0.8 (Hogan 1985); effective mass of fingers and hand (~0.2-0.3 kg).
- ``lapse_rate_per_min`` lognormal median 2.0 /min, sigma 0.7 and
  ``lapse_mean_s`` 0.7 s (exponential durations, capped 2.5 s): attention lapses / glances
  away (mind-wandering and visual distraction episodes of 0.5-2 s, Wickens & Hollands;
  driving glance studies, Klauer et al. 2006). The wide individual spread (sigma 0.7)
  makes a few subjects lapse-prone, as individual differences go.
- ``start_delay_s`` U(0.5, 1.5) s: time before the first stylus motion.
- ``target_speed`` 0.9 m/s: speed when passing over a target (target radius 0.3 m).
- ``practice_exponent`` 0.1, the same for every subject (:func:`practised`): practice
  over the session. Each subject flies 24 trials, three blocks of 8 in a Latin-square
  order, like the paper's subjects. The square balances a learning effect across the
  conditions, but it does not take it out of any one subject's comparison of them: a
  subject's third block is flown with more practice than its first. Task time falls as a
  power of the number of trials practised (the power law of practice, Newell &
  Rosenbloom 1981, in Anderson (ed.) "Cognitive skills and their acquisition"; for one
  learner the curve is often closer to an exponential, Heathcote, Brown & Mewhort 2000,
  Psychon Bull Rev 7:185, whose early gains look alike). Here the cruise speed of the
  n-th trial is ``v_pref (n / n_mid)^0.1``, with n_mid = 12.5, the session's middle. So
  ``v_pref`` is the mid-session speed, and the mean of the last block is 18 % above the
  first's (x0.889, x0.998, x1.050). Not from the paper: it reports no block effect.
  Not calibrated either: 0.05 and 0.1 were each run once over the full study (with the
  calibration of the model without practice), and 0.1 kept: V_avg's F was 3.6 with
  0.05 and 0.99 with 0.1. That choice saw the CBF results, so the V_avg finding, which
  rests on CBF, is not a clean prediction.

The pilot never yaws: at the paper's 0.038 rad/s a 90 deg turn takes 41 s, longer than a
trial, so like most subjects it translates sideways with the stylus (fixed heading).

The response to force (:class:`ForceResponse`; the same for every subject). A hand that
is only a spring yields to every force, so any force that points away from walls can only
help; the paper's subjects failed as often with PRF as without haptics and travelled
further. People respond to a force cue in three ways the model adds, each on the *cue*:
the rendered force less the device springs the pilot has learnt (device plane, N). With
no force (condition N) none of them acts, so condition N is the base pilot unchanged.

- **Co-contraction** (``cocontraction_*``, ``expectation_tau_s``): the hand stiffens when
  the force departs from what it has come to expect, and relaxes as the force becomes
  expected. Stiffness ``hand_k (1 + g min(|cue - expected| / F_ref, 1))``, damping scaled
  to keep the damping ratio; g = 0.5, F_ref = 1 N, rise 0.07 s, relax 1 s, expectation a
  1 s running mean of the cue. People raise arm impedance against unpredictable forces
  and lower it as an internal model forms (Burdet et al. 2001, Nature 414:446; Franklin
  et al. 2003, J Neurophysiol 90:3270); co-contraction doubles endpoint stiffness and more
  (Perreault et al. 2004, Exp Brain Res 157:507); the rise is at reflex latency, 50-100
  ms (long-latency stretch response, Pruszynski & Scott 2012, Exp Brain Res 218:341).
  Not calibrated.
- **Correction after a reaction time** (``correction_*``): the pilot pushes back against
  the cue it felt ``correction_delay_s`` = 0.15 s ago, building up with tau 0.2 s, as far
  as it distrusts the device: ``F_corr -> -g_c (1 - trust) cue(t - 0.15 s)``, g_c = 1
  (in the steady state a distrusted cue is cancelled, as people hold a posture against a
  steady load). Voluntary responses to a force perturbation start 100-150 ms after its
  onset (Lee & Tatton 1975, Can J Neurol Sci 2:285; Pruszynski & Scott 2012). Not
  calibrated.
- **Compliance with a trusted cue** (``compliance_gain``, *calibrated*): the same
  voluntary response, after the same reaction time and build-up, goes *with* the cue as
  far as the pilot trusts the device: ``F_vol -> (g_y trust - g_c (1 - trust)) cue(t -
  0.15 s)``. An operator who accepts a guidance force gives way to it, further than a
  relaxed hand would (the "force task" of neuromuscular studies of haptic support:
  admittance above the relaxed arm's; Abbink, Mulder & Boer 2012, Cogn Tech Work 14:19;
  Abbink et al. 2011, IEEE T-SMC B 41:1239), and reliance on an aid follows trust in it
  (Lee & See 2004). With g_y = 0 the hand yields only as its spring does. Added after
  the held-out CBF prediction (15 failures against the paper's 3) was traced to a hand
  that never gave way to a saturated cue; g_y is fitted on PRF only (stage 2).
- **Trust and attention** (``trust_*``, ``notice_n``, ``explain_horizon_s``,
  ``distraction_*``): at every visual update a cue of at least ``notice_n`` = 0.25 N (a
  Weber fraction of ~10 % of the 2-3 N the hand exerts; Jones 1989, Perception 18:681) is
  judged against the pilot's own view. It is *warranted* if it opposes (by more than
  100 deg) a motion, the vehicle's or the one the pilot now commands, that reaches a
  surface within ``explain_horizon_s`` = 3 s (time-to-contact judgements, Lee 1976; the
  2-3 s of forward-collision warnings), or if the pilot is inside its own wall reflex;
  otherwise it is *needless* (a false alarm). Trust rises on warranted cues (0.5 /s) and
  falls on needless ones (``trust_loss_per_s``, *calibrated*): trust follows the
  reliability an operator experiences (Lee & Moray 1992, Ergonomics 35:1243; Lee & See
  2004, Human Factors 46:50), and compliance falls with false alarms ("cry wolf",
  Breznitz 1984; Bliss et al. 1995, Ergonomics 38:2300). A needless cue from a device the
  pilot distrusts also draws its eyes from the view to check: its perception noise is
  multiplied by ``1 + distraction_gain x (1 - trust)`` (*calibrated*), decaying with
  ``distraction_tau_s`` (*calibrated*). False-alarm-prone automation degrades the
  concurrent task, in UAV control too (Dixon & Wickens 2006, Human Factors 48:474; Dixon
  et al. 2007, Human Factors 49:564); tactile cues capture attention (Spence & Ho 2008,
  IEEE Trans Haptics 1:121).
- **Trust carried from trial to trial** (``trust_carryover``, 0 = off, the published
  value): a subject flies a condition's trials in one block, with the same device, and
  trust is learnt over them rather than renewed at each trial. With ``trust_carryover``
  = c a trial starts at ``trust_initial + c (T_prev - trust_initial)``, T_prev the trust
  the subject's previous trial of that block ended with (the first trial of a block
  starts at ``trust_initial``). Lee & Moray (1992, Ergonomics 35:1243) fitted trust in
  an automated plant as a time series in which each trial's trust follows the previous
  trial's and the automation's performance; Hoff & Bashir (2015, Human Factors 57:407)
  call this learnt, dynamic trust. :func:`sim.study.run_block` applies it: a block's
  trials then run in order, in one process.

Calibration (``python -m sim.calibrate``: 12 subjects x 8 trials, seed 0, the paper's
map, servo 100 Hz / physics 200 Hz, the study's default rates, and its rendering: the
force laws without the port's passivity controller, as the paper's device; each block
flown at its place in the subjects' Latin-square orders, with the practice it has there;
CBF is not run before both choices are made). Which condition informed which parameter
(a tie in loss goes to the point nearest the grid's centre, the middle of the prior
ranges; an even-length axis counts its lower middle):

- **Stage 1, condition N -> the base pilot.** The medians of ``v_pref`` and
  ``pos_noise_m`` on a grid, loss |failures - 23| (the paper's 23 of 96). With no force,
  nothing of the force response acts. N failures of 96 | mean T_trial of successes (s)::

      v_pref | pos_noise_m   0.075       0.078       0.081       0.084
      1.15                   16 | 35.0   20 | 35.4   22 | 35.2   24 | 35.4
      1.20                   18 | 33.8   22 | 33.9   26 | 34.3   28 | 34.8
      1.25                   26 | 33.3   27 | 33.5   32 | 33.6   30 | 33.6
      1.30                   24 | 33.0   29 | 33.1   31 | 33.9   36 | 33.8

  Chosen: v_pref 1.20 m/s, pos_noise 0.078 m (22 failures, loss 1; 1.15 / 0.081,
  1.15 / 0.084 and 1.30 / 0.075 tie, and the tie goes to the centre): the same point as
  before practice was modelled (then 23 failures). The lowest points lie along a ridge,
  not at random: every point flies the same subjects and seeds, and a logistic surface
  in v_pref and pos_noise fits the 16 counts with deviance 2.1 on 13 degrees of freedom
  (binomial, of 96), crossing 23 from about 1.15 / 0.082 to 1.25 / 0.075. One count
  cannot fix two parameters; the tie rule takes the ridge's point at the centre. T_trial
  falls with v_pref by about 2 s per 0.15 m/s (corners and targets cap the speed) and was
  not tuned. The crashes come mostly from noisy perception while flying
  sideways or backwards along the east lane, and from overshoot at the corners. Earlier
  versions: at a 25 Hz servo the same count came at 1.25 / 0.072 (N crashes more at 25
  Hz); a first version with a 0.5 m minimum aim distance crashed 36/96 at 1.45 / 0.08,
  and the 1.0 m minimum, Land & Horwood's far point, brought that to 28.
- **Stage 2, condition PRF (against stage 1's N trials) -> the response to force.**
  ``compliance_gain`` x ``distraction_gain`` x ``trust_loss_per_s`` on a grid
  (``distraction_tau_s`` 0.5 s stays where an earlier three-axis grid put it, at a 25 Hz
  servo, before compliance existed); ``compliance_gain`` is a fraction of the cue, from 0
  (the hand yields only as its spring does) to 1 (the pilot goes along with a cue it
  fully trusts), the ends of its prior range. Loss |failures - 25| / 5 (the paper's 25 of
  96, in Poisson s.d.) + 1 for each PRF-vs-N result of the paper the run misses (D_total
  PRF > N significant; V_avg, T_trial and T_collision n.s.). PRF failures of 96, D_total
  PRF - N (m), loss (N: 22 failures)::

      trust loss 0.5 /s
      compliance | distraction gain:  1.5           2.0           2.5           3.0           3.5
      0.0                             15 -0.64 3.0  19 +0.14 3.2  20 +0.45 2.0  24 +0.42 1.2  28 +0.34 1.6
      0.25                            16 +0.28 2.8  16 +0.54 2.8  15 +0.60 3.0  21 +0.35 1.8  21 +0.35 1.8
      0.5                             15 +0.13 3.0  16 +0.15 2.8  17 +0.63 2.6  20 +0.30 2.0  18 +0.45 2.4
      0.75                            14 -0.27 3.2  16 -0.40 2.8  18 -0.03 2.4  16 +0.16 2.8  16 +0.68 2.8
      1.0                             12 -0.26 4.6  13 -0.11 3.4  13 +0.03 3.4  15 +0.23 3.0  16 +0.02 2.8

      trust loss 1 /s
      compliance | distraction gain:  1.5           2.0           2.5           3.0           3.5
      0.0                             19 +0.22 2.2  25 +0.11 1.0  24 +0.62 1.2  27 +0.56 1.4  30 +0.27 2.0
      0.25                            19 +0.25 2.2  26 +0.41 1.2  24 +0.55 1.2  25 +0.32 1.0  26 +0.50 1.2
      0.5                             16 +0.33 2.8  21 +0.53 1.8  24 +0.27 1.2  27 +0.36 1.4  31 +0.26 2.2
      0.75                            18 +0.15 2.4  21 +0.17 1.8  23 +0.02 1.4  24 +0.04 1.2  29 +0.52 1.8
      1.0                             15 -0.09 3.0  17 +0.01 2.6  21 +0.33 1.8  22 +0.41 1.6  27 +0.73 1.4

      trust loss 2 /s
      compliance | distraction gain:  1.5           2.0           2.5           3.0           3.5
      0.0                             24 +0.71 1.2  27 +0.50 1.4  30 +0.41 2.0  30 +0.54 2.0  43 +1.06 4.6
      0.25                            24 +0.16 1.2  27 +0.52 1.4  28 +0.04 1.6  34 +0.37 2.8  39 +0.82 3.8
      0.5                             23 +0.70 1.4  25 +0.59 1.0  29 +0.67 1.8  29 +1.31 1.8  38 +0.95 3.6
      0.75                            21 +0.41 1.8  24 +0.53 1.2  29 +1.50 1.8  32 +0.87 2.4  40 +0.72 4.0
      1.0                             22 +0.34 1.6  21 +0.96 1.8  27 +0.76 1.4  28 +1.11 0.6  32 +1.48 2.4

      trust loss 3 /s
      compliance | distraction gain:  1.5           2.0           2.5           3.0           3.5
      0.0                             27 +0.67 1.4  27 +0.56 1.4  29 +0.64 1.8  39 +0.87 2.8  43 +1.67 4.6
      0.25                            24 +0.48 1.2  28 +0.71 1.6  33 +0.41 2.6  39 +1.04 3.8  45 +1.37 6.0
      0.5                             25 +0.58 1.0  28 +0.75 1.6  32 +0.25 2.4  33 +1.18 2.6  45 +0.91 5.0
      0.75                            25 +0.14 1.0  28 +0.60 1.6  33 +0.39 2.6  38 +0.92 3.6  43 +0.82 4.6
      1.0                             23 +0.70 1.4  27 +0.59 1.4  28 +1.23 1.6  40 +1.69 4.0  46 +1.83 5.2

  Chosen: compliance 1.0, distraction gain 3.0, trust loss 2 /s (28 failures; D_total
  +1.11 m, p 0.029, and V_avg, T_trial, T_collision n.s.: no miss; loss 0.6, the only
  point below 1.0). It is the only point of the 100 where D_total PRF > N is significant
  beside the other three, so the pick rests on one significance test at one point: five
  points lose 1.0 and eleven 1.2. Its compliance is at the top of the prior range, where
  the pilot goes fully along with a cue it trusts. The trust-loss 1 /s slice is the
  previous, two-axis grid, point for point (it held trust loss at 1 /s and chose
  compliance 0.25 / distraction 3.0, 25 failures, D_total +0.32 m n.s., loss 1.0); the
  three-axis grid (stop 32) was run because ``python -m sim.reach`` had shown that
  trust loss 2 /s fits PRF better. Larger trust losses crash PRF more, and D_total PRF >
  N comes with them: PRF's extra distance rises with trust loss and distraction, as its
  crashes do. Before practice was modelled the two-axis grid chose 0.75 / 3.0 (26
  failures, loss 1.2).
- **Held out, after the choice** (``--held-out``; ``--held-out-within 0.6`` flies only
  the points near the best): CBF failures of 96 at the 17 stage-2 points within 0.6 of
  the best loss (the paper: 3). compliance / distraction gain / trust loss (/s): loss,
  CBF failures::

      1.0  / 3.0 / 2    0.6   15 (chosen)
      0.0  / 2.0 / 1    1.0   19        0.0  / 1.5 / 2    1.2   20
      0.25 / 3.0 / 1    1.0   20        0.0  / 2.5 / 1    1.2   18
      0.5  / 1.5 / 3    1.0   20        0.0  / 3.0 / 0.5  1.2   18
      0.5  / 2.0 / 2    1.0   21        0.25 / 1.5 / 2    1.2   20
      0.75 / 1.5 / 3    1.0   14        0.25 / 1.5 / 3    1.2   23
                                        0.25 / 2.0 / 1    1.2   15
                                        0.25 / 2.5 / 1    1.2   14
                                        0.25 / 3.5 / 1    1.2   21
                                        0.5  / 2.5 / 1    1.2   14
                                        0.75 / 2.0 / 2    1.2   18
                                        0.75 / 3.0 / 1    1.2   13

  And over the trust-loss 1 /s slice (the previous, two-axis calibration's grid, all 25
  points)::

      compliance | distraction gain:  1.5  2.0  2.5  3.0  3.5
      0.0                             18   19   18   23   22
      0.25                            15   15   14   20   21
      0.5                             13   14   14   16   22
      0.75                            11   12   12   13   16
      1.0                             11   11   12   13   12

  PRF cannot tell these points apart well (above), but CBF's prediction moves from 13 to
  23 over the 17 near-best points and from 11 to 23 over the slice: compliance is what
  decides how far a pilot follows the CBF's push, and PRF's failures hardly depend on it.
  The paper's 3 is below every point.

  Why no point gets near 3 (the report's crash table, after the choice): 11 of CBF's 15
  crashes are into the central block, and 10 of those have no force at impact. In 5 of
  them the force had been 3.0-3.7 N over the last 0.5 s; the other 5 (4 of them subject
  8's) had no force at all over that time. 7 of the 15 are subject 8's, in the 8 trials
  of its first block. As the approach speeds up, the paper's
  super-ellipse row credits the barrier's curvature as braking and stops asking for any
  (``companion/barriers.py``): the cue lasts a few tenths of a second before impact, or
  never comes, and these pilots follow it too little and too late. A pilot that follows
  it fully and at once does avoid most of them (``python -m sim.reach``: the family's
  setting most favourable to the CBF fails 4 times under this barrier), but then it
  follows PRF too, and PRF fails 5 times, not 25. Over a 25-setting grid of compliance,
  trust loss and distraction (``python -m sim.reach``; README, "What the pilot family can
  reach") PRF's and CBF's failures move together (r = 0.91): every setting with PRF at 20
  or more has CBF at 12 or more. With the distance barrier they come loose (r = 0.68; one
  setting, compliance 1.0 / trust loss 2 /s / distraction 2.0, reproduces 6 of 7
  findings; the calibration chose its neighbour, distraction 3.0). With only the box
  barrier changed to the signed distance (``--rectangle-barrier distance``, this
  population, nothing of the pilot changed) CBF failed 6 times, none without force at
  impact, and 5 of the 7 findings reproduce; with the vehicle flying the safe command
  (filter mode: no force, so no response to it) 0. That was run after CBF's results were
  seen, so it is a diagnosis, not a prediction; the study flies the paper's
  super-ellipse. The held-out spread with the distance barrier at the 17 near-best
  points (``--held-out --held-out-within 0.6 --rectangle-barrier distance``), CBF
  failures of 96: 6 at the chosen point; 9, 9, 9, 10 and 12 at the five points that lose
  1.0 (under the super-ellipse 14-21); 13 at 0.0 / 1.5 / 2 (loss 1.2). Over the
  trust-loss 1 /s slice (at the two-axis calibration)::

      compliance | distraction gain:  1.5  2.0  2.5  3.0  3.5
      0.0                             12   12   12   12   12
      0.25                             9   10   10   10   11
      0.5                              8    8    9    9    9
      0.75                             8    7    7    8    8
      1.0                              5    6    7    6    8

Drawing other subjects moves every count a lot: with the base pilot and a plain-spring
hand (at the earlier 50 Hz physics), N gave 22, 15 and 6 failures with seeds 0, 1 and 2, more than the Poisson noise
sqrt(23) ~ 5 of the paper's own count. The calibration is of this population (seed 0),
as the paper's numbers are of its 12 subjects. Before the response to force (a hand that
was a spring), the same population gave PRF 15 and CBF 8 failures: PRF helped, unlike
the paper's subjects. The study's report shows what the calibrated model predicts for
CBF, held out.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, NamedTuple

import numpy as np
from numba import njit
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from companion.maps import Map
from companion.params import TeleopParams
from companion.teleop import world_to_body_floats
from drivers.sim import HandAction, PaperSprings, StylusState
from sim.collision import CollisionMap

__all__ = [
    "ROUTE_CLEARANCE_COST_M",
    "ForceResponse",
    "Observation",
    "Pilot",
    "PilotParams",
    "Population",
    "Route",
    "Scene",
    "draw_subjects",
    "practised",
]


# ----------------------------------------------------------------------------- params
def _with_updates(obj: Any, values: dict[str, Any]) -> Any:
    """``dataclasses.replace`` that names an unknown field instead of a TypeError."""
    names = {f.name for f in fields(obj)}
    for key in values:
        if key not in names:
            raise ValueError(f"{type(obj).__name__} has no field {key!r}")
    return replace(obj, **values)


@dataclass(frozen=True)
class ForceResponse:
    """How the pilot's hand responds to the device's force (units in the names): the same
    for every subject of a population, calibrated on condition PRF (see the module
    docstring). Field names match :class:`PilotParams`."""

    cocontraction_gain: float = 0.5
    cocontraction_ref_n: float = 1.0
    cocontraction_rise_s: float = 0.07
    cocontraction_relax_s: float = 1.0
    expectation_tau_s: float = 1.0
    correction_gain: float = 1.0
    compliance_gain: float = 1.0
    correction_delay_s: float = 0.15
    correction_build_s: float = 0.2
    trust_initial: float = 1.0
    trust_loss_per_s: float = 2.0
    trust_gain_per_s: float = 0.5
    notice_n: float = 0.25
    explain_horizon_s: float = 3.0
    distraction_gain: float = 3.0
    distraction_tau_s: float = 0.5
    trust_carryover: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"ForceResponse.{f.name}: must be a finite number >= 0, got {v!r}")
        if max(self.trust_initial, self.trust_carryover) > 1.0 or max(self.correction_gain, self.compliance_gain) > 1.5:
            raise ValueError(
                "ForceResponse: trust_initial and trust_carryover must be <= 1, "
                "correction_gain and compliance_gain <= 1.5"
            )
        for name in ("cocontraction_ref_n", "cocontraction_rise_s", "cocontraction_relax_s", "expectation_tau_s",
                     "correction_build_s", "distraction_tau_s"):  # fmt: skip
            if getattr(self, name) <= 0.0:
                raise ValueError(f"ForceResponse.{name}: must be > 0")

    def with_updates(self, **values: float) -> ForceResponse:
        """A copy with some values replaced (unknown names are errors)."""
        return _with_updates(self, values)


_FR = ForceResponse()

#: How strongly the pilot's mental route (:meth:`Route.plan`) prefers clearance over
#: length (m): a grid step costs its length times ``1 + ROUTE_CLEARANCE_COST_M / c``, c
#: the vehicle disc's clearance there. At 0.6 m the paper hallway's route runs along the
#: lanes' middles (0.75 m clear) and passes the inside of each of its four corners 0.59 m
#: clear. Not from a source and not calibrated (the value of the study's first version).
#: People cut corners more than that: drivers' commonest track through a curve cuts its
#: inside (Spacek 2005, J Transp Eng 131:669), and walkers keep a "shy distance" of about
#: 0.3-0.45 m from walls (Fruin 1971, "Pedestrian planning and design"), which 0.2 m
#: would give (0.38 m at the corners). Tried at 0.2 m (a diagnosis; the README's study
#: section, on the two-axis stage 2): PRF's distance over N's rose to +0.2 to +1.3 m over
#: the first 20 points of that grid (significant at one), but PRF's extra time came with it (T_trial PRF >
#: N significant at 14 of them, where the paper has n.s.); the base pilot's fit moved to
#: its grid's corner (1.30 m/s / 0.075 m, N 23 failures, on a grid whose neighbours
#: differ by up to 11), and stage 2's best loss was 1.2 (the then published point's 1.0). Not
#: adopted.
ROUTE_CLEARANCE_COST_M = 0.6


@dataclass(frozen=True)
class PilotParams:
    """One subject's parameters (units in the names; see the module docstring)."""

    v_pref: float = 1.20  # m/s
    a_lat: float = 1.1  # m/s^2
    a_dec: float = 1.5  # m/s^2
    reaction_s: float = 0.25  # s
    lookahead_s: float = 1.0  # s
    ttc_s: float = 0.9  # s
    pos_noise_m: float = 0.078  # m
    noise_tau_s: float = 1.0  # s
    vel_noise: float = 0.1  # fraction of speed
    motor_noise: float = 0.08  # fraction of the command
    hand_k: float = 120.0  # N/m
    hand_zeta: float = 0.7  # 1
    hand_mass_kg: float = 0.25  # kg
    lapse_rate_per_min: float = 2.0  # 1/min
    lapse_mean_s: float = 0.7  # s
    start_delay_s: float = 1.0  # s
    target_speed: float = 0.9  # m/s
    wall_reflex_m: float = 0.3  # m of perceived clearance below which the pilot steers away
    lookahead_min_m: float = 1.0  # m, shortest aim-point distance
    practice_exponent: float = 0.1  # 1: v_pref grows as (n / n_mid)^this over a session (see practised())
    # the response to force (see ForceResponse and the module docstring)
    cocontraction_gain: float = _FR.cocontraction_gain  # 1: extra stiffness (fraction of hand_k) at full surprise
    cocontraction_ref_n: float = _FR.cocontraction_ref_n  # N of unexpected force at which the stiffening saturates
    cocontraction_rise_s: float = _FR.cocontraction_rise_s  # s
    cocontraction_relax_s: float = _FR.cocontraction_relax_s  # s
    expectation_tau_s: float = _FR.expectation_tau_s  # s: the force the hand has come to expect (a running mean)
    correction_gain: float = _FR.correction_gain  # 1: fraction of a distrusted cue the pilot pushes back against
    compliance_gain: float = _FR.compliance_gain  # 1: fraction of a trusted cue the pilot moves along with
    correction_delay_s: float = _FR.correction_delay_s  # s
    correction_build_s: float = _FR.correction_build_s  # s
    trust_initial: float = _FR.trust_initial  # 1
    trust_loss_per_s: float = _FR.trust_loss_per_s  # 1/s while a cue is felt that the pilot's own view calls needless
    trust_gain_per_s: float = _FR.trust_gain_per_s  # 1/s while a cue is felt that its view calls warranted
    notice_n: float = _FR.notice_n  # N: a cue weaker than this is not judged
    explain_horizon_s: float = (
        _FR.explain_horizon_s
    )  # s: a cue opposing a motion that reaches a surface this soon is warranted
    distraction_gain: float = (
        _FR.distraction_gain
    )  # 1: extra perception noise (fraction) while a needless cue holds attention
    distraction_tau_s: float = _FR.distraction_tau_s  # s: attention returns to the view after a needless cue
    trust_carryover: float = (
        _FR.trust_carryover
    )  # 1: a trial starts at the trust the subject's previous trial of its condition ended with; 0: at trust_initial

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Population:
    """The distributions per-subject :class:`PilotParams` are drawn from.

    Lognormal entries are (median, sigma of log); normal entries (mean, sd, lo, hi).
    """

    v_pref: tuple[float, float] = (1.20, 0.15)
    a_lat: tuple[float, float] = (1.1, 0.25)
    a_dec: tuple[float, float] = (1.5, 0.2)
    hand_k: tuple[float, float] = (120.0, 0.25)
    pos_noise_m: tuple[float, float] = (0.078, 0.25)
    lapse_rate_per_min: tuple[float, float] = (2.0, 0.7)
    reaction_s: tuple[float, float, float, float] = (0.25, 0.04, 0.15, 0.40)
    lookahead_s: tuple[float, float, float, float] = (1.0, 0.15, 0.6, 1.5)
    ttc_s: tuple[float, float, float, float] = (0.9, 0.15, 0.5, 1.4)
    start_delay_s: tuple[float, float] = (0.5, 1.5)  # uniform
    practice_exponent: float = 0.1  # the same for every subject (see practised())
    force_response: ForceResponse = field(default_factory=ForceResponse)

    def with_updates(self, **values: Any) -> Population:
        """A copy with some distributions replaced (e.g. ``v_pref=(1.6, 0.15)``)."""
        return _with_updates(self, values)

    def draw(self, rng: np.random.Generator) -> PilotParams:
        """One subject."""

        def logn(spec: tuple[float, float]) -> float:
            return float(spec[0] * math.exp(spec[1] * rng.standard_normal()))

        def norm(spec: tuple[float, float, float, float]) -> float:
            return float(np.clip(spec[0] + spec[1] * rng.standard_normal(), spec[2], spec[3]))

        return PilotParams(
            v_pref=logn(self.v_pref),
            a_lat=logn(self.a_lat),
            a_dec=logn(self.a_dec),
            hand_k=logn(self.hand_k),
            pos_noise_m=logn(self.pos_noise_m),
            lapse_rate_per_min=logn(self.lapse_rate_per_min),
            reaction_s=norm(self.reaction_s),
            lookahead_s=norm(self.lookahead_s),
            ttc_s=norm(self.ttc_s),
            start_delay_s=float(rng.uniform(*self.start_delay_s)),
            practice_exponent=self.practice_exponent,
            **asdict(self.force_response),
        )


def practised(params: PilotParams, trial_number: int, session_trials: int) -> PilotParams:
    """The subject as it flies trial ``trial_number`` (1-based) of a session of
    ``session_trials``: cruise speed ``v_pref (n / n_mid)^practice_exponent`` with
    n_mid = (session_trials + 1) / 2, so ``v_pref`` is the speed at the session's middle
    and a one-trial session is unchanged (the power law of practice, see the module
    docstring). Everything else is the subject's own."""
    if not 1 <= trial_number <= session_trials:
        raise ValueError(f"trial_number must be in [1, {session_trials}], got {trial_number}")
    middle = 0.5 * (session_trials + 1)
    return replace(params, v_pref=params.v_pref * (trial_number / middle) ** params.practice_exponent)


def draw_subjects(n: int, seed: int, population: Population | None = None) -> list[PilotParams]:
    """``n`` subjects, subject ``i`` from ``default_rng([seed, i])`` (stable when n changes)."""
    pop = population or Population()
    return [pop.draw(np.random.default_rng([seed, 0x5EB, i])) for i in range(n)]


# ------------------------------------------------------------------------------ scene
class Scene:
    """What the first-person view shows of the hallway: distances to real walls (m).

    Uses the emulator's exact nearest-surface query (true geometry, not the CBF's
    super-ellipses or barrier values); the pilot adds its own perception noise.
    """

    def __init__(self, m: Map, cutoff_m: float = 3.0) -> None:
        self.map = m
        self.radius = m.vehicle_radius_m
        self.cutoff = float(cutoff_m)
        self.collision = CollisionMap.from_map(m, cutoff=self.cutoff)

    def nearest(self, p: np.ndarray) -> tuple[float, np.ndarray]:
        """(distance from the vehicle centre to the nearest surface m, unit normal away from it)."""
        d, nx, ny, _, _ = self.collision.query(float(p[0]), float(p[1]))
        return float(d), np.array((nx, ny))

    def ray(self, p: np.ndarray, direction: np.ndarray, max_range: float = 6.0) -> float:
        """Free distance (m) from ``p`` along unit ``direction`` to a surface (sphere tracing:
        steps of at most the cutoff, a hit within 2 cm, 32 steps at most)."""
        return self.collision.march(
            float(p[0]), float(p[1]), float(direction[0]), float(direction[1]), float(max_range), self.cutoff
        )


# ------------------------------------------------------------------------------ route
@dataclass(frozen=True)
class Route:
    """The pilot's mental route: a smooth path (m, NED) from the start through every target.

    ``points`` (n, 2), ``s`` arc length (n,), ``target_index`` the path index of each
    target, ``curvature`` (1/m, n).
    """

    points: np.ndarray
    s: np.ndarray
    target_index: tuple[int, ...]
    curvature: np.ndarray

    @classmethod
    def plan(
        cls, m: Map, resolution_m: float = 0.1, smooth_m: float = 0.35, clearance_cost_m: float = ROUTE_CLEARANCE_COST_M
    ) -> Route:
        """Shortest clearance-weighted grid path through the targets, smoothed and resampled.

        A step of the grid path costs its length times ``1 + clearance_cost_m / c``, c the
        vehicle disc's clearance (m) there: the larger ``clearance_cost_m`` (m), the wider
        the route keeps from walls and the less it cuts the inside of a corner (see
        :data:`ROUTE_CLEARANCE_COST_M`).
        """
        if not (math.isfinite(clearance_cost_m) and clearance_cost_m >= 0.0):
            raise ValueError(f"Route.plan: clearance_cost_m must be a finite number >= 0, got {clearance_cost_m!r}")
        r = m.vehicle_radius_m
        pts = [m.start.position, *[np.array(t.position) for t in m.targets]]
        if m.boundary is not None:
            lo = np.array((m.boundary.north_min, m.boundary.east_min))
            hi = np.array((m.boundary.north_max, m.boundary.east_max))
        else:
            allp = np.array(pts)
            lo, hi = allp.min(axis=0) - 5.0, allp.max(axis=0) + 5.0
        nx = math.ceil((hi[0] - lo[0]) / resolution_m) + 1
        ny = math.ceil((hi[1] - lo[1]) / resolution_m) + 1
        if nx * ny > 400_000:
            raise ValueError(f"map {m.name!r} too large for the route planner ({nx}x{ny} cells)")
        col = CollisionMap.from_map(m, cutoff=3.0)
        gx = lo[0] + resolution_m * np.arange(nx)
        gy = lo[1] + resolution_m * np.arange(ny)
        clear = np.empty((nx, ny))
        for i in range(nx):
            for j in range(ny):
                clear[i, j] = col.query(float(gx[i]), float(gy[j]))[0] - r
        free = clear > 0.05
        idx = -np.ones((nx, ny), dtype=np.int64)
        idx[free] = np.arange(int(free.sum()))
        weight = 1.0 + clearance_cost_m / np.maximum(clear, 0.05)
        rows: list[np.ndarray] = []
        cols: list[np.ndarray] = []
        vals: list[np.ndarray] = []
        for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
            j0, j1 = max(0, -dj), ny - max(0, dj)

            def a_of(arr: np.ndarray, di: int = di, j0: int = j0, j1: int = j1) -> np.ndarray:
                return arr[0 : nx - di, j0:j1]

            def b_of(arr: np.ndarray, di: int = di, dj: int = dj, j0: int = j0, j1: int = j1) -> np.ndarray:
                return arr[di:nx, j0 + dj : j1 + dj]

            ok = a_of(free) & b_of(free)
            length = resolution_m * math.hypot(di, dj)
            rows.append(a_of(idx)[ok])
            cols.append(b_of(idx)[ok])
            vals.append(0.5 * (a_of(weight)[ok] + b_of(weight)[ok]) * length)
        n_free = int(free.sum())
        graph = coo_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_free, n_free)
        ).tocsr()
        coords = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1)[free]

        def cell(p: np.ndarray) -> int:
            i = round((p[0] - lo[0]) / resolution_m)
            j = round((p[1] - lo[1]) / resolution_m)
            if 0 <= i < nx and 0 <= j < ny and idx[i, j] >= 0:
                return int(idx[i, j])
            d = np.hypot(coords[:, 0] - p[0], coords[:, 1] - p[1])
            return int(np.argmin(d))

        path: list[np.ndarray] = [pts[0]]
        target_raw: list[int] = []
        for a_pt, b_pt in itertools.pairwise(pts):
            src, dst = cell(a_pt), cell(b_pt)
            dist, pred = dijkstra(graph, directed=False, indices=src, return_predecessors=True)
            if not math.isfinite(float(dist[dst])):
                raise ValueError(f"map {m.name!r}: no route to target at {b_pt.tolist()}")
            leg = [dst]
            guard = 0
            while leg[-1] != src and guard < n_free:
                leg.append(int(pred[leg[-1]]))
                guard += 1
            leg.reverse()
            path.extend(coords[k] for k in leg[1:])
            path.append(b_pt)
            target_raw.append(len(path) - 1)
        raw = np.array(path)
        return cls._finish(raw, target_raw, col, r, smooth_m)

    @classmethod
    def _finish(cls, raw: np.ndarray, target_raw: list[int], col: CollisionMap, r: float, smooth_m: float) -> Route:
        seg = np.hypot(*np.diff(raw, axis=0).T)
        s_raw = np.concatenate(([0.0], np.cumsum(seg)))
        step = 0.05
        s = np.arange(0.0, s_raw[-1], step)
        s = np.append(s, s_raw[-1])
        pts = np.stack([np.interp(s, s_raw, raw[:, 0]), np.interp(s, s_raw, raw[:, 1])], axis=1)
        target_s = [float(s_raw[k]) for k in target_raw]
        for sigma in (smooth_m, smooth_m / 2, 0.0):
            sm = _gaussian_smooth(pts, sigma / step) if sigma > 0 else pts
            ok = all(col.query(float(q[0]), float(q[1]))[0] - r > 0.02 for q in sm)
            if ok:
                pts = sm
                break
        # pin the targets: the route passes exactly over each target centre
        tidx = tuple(int(np.argmin(np.abs(s - ts))) for ts in target_s)
        for k, i in zip(tidx, range(len(tidx)), strict=True):
            pts[k] = raw[target_raw[i]]
        seg = np.hypot(*np.diff(pts, axis=0).T)
        s = np.concatenate(([0.0], np.cumsum(seg)))
        heading = np.unwrap(np.arctan2(np.gradient(pts[:, 1]), np.gradient(pts[:, 0])))
        ds = np.maximum(np.gradient(s), 1e-6)
        curvature = np.abs(np.gradient(heading) / ds)
        curvature = _gaussian_smooth(curvature[:, None], 0.2 / step)[:, 0]
        return cls(pts, s, tidx, curvature)

    @property
    def step(self) -> float:
        """Mean spacing of the path points (m)."""
        return self.length / max(len(self.s) - 1, 1)

    @property
    def length(self) -> float:
        """Total length (m)."""
        return float(self.s[-1])

    def speed_profile(self, v_pref: float, a_lat: float, a_dec: float, target_speed: float) -> np.ndarray:
        """Planned speed along the route (m/s): corner limit sqrt(a_lat/kappa), slowed over
        targets, and a backward pass with deceleration ``a_dec``."""
        v = np.minimum(v_pref, np.sqrt(a_lat / np.maximum(self.curvature, 1e-6)))
        for k in self.target_index:
            v[k] = min(v[k], target_speed)
        ds = np.diff(self.s)
        for i in range(len(v) - 2, -1, -1):
            v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * a_dec * ds[i]))
        return v

    def project(self, p: np.ndarray, lo: int, hi: int) -> int:
        """Index of the path point nearest ``p`` among indices [lo, hi)."""
        lo = max(0, lo)
        hi = min(len(self.s), max(hi, lo + 1))
        return int(_nearest_index(self.points, lo, hi, float(p[0]), float(p[1])))


@njit(cache=True, fastmath=False)
def _nearest_index(points: np.ndarray, lo: int, hi: int, px: float, py: float) -> int:
    """The index in [lo, hi) of the row of ``points`` (n, 2) nearest (px, py), the first
    on a tie (as ``np.argmin`` of the squared distances)."""
    best = lo
    best_d = np.inf
    for i in range(lo, hi):
        dx = points[i, 0] - px
        dy = points[i, 1] - py
        d = dx * dx + dy * dy
        if d < best_d:
            best_d = d
            best = i
    return best


def _gaussian_smooth(x: np.ndarray, sigma_samples: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 with edge padding; endpoints unchanged."""
    if sigma_samples <= 0:
        return x.copy()
    half = math.ceil(3 * sigma_samples)
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma_samples) ** 2)
    k /= k.sum()
    padded = np.concatenate([np.repeat(x[:1], half, axis=0), x, np.repeat(x[-1:], half, axis=0)])
    out = np.stack([np.convolve(padded[:, c], k, mode="valid") for c in range(x.shape[1])], axis=1)
    out[0], out[-1] = x[0], x[-1]
    return out


# ------------------------------------------------------------------------------ pilot
class Observation(NamedTuple):
    """The true state the pilot's eyes sample: position (m, NED), velocity (m/s), yaw
    (rad) and the index of the next target not yet inspected (the display shows it)."""

    position: np.ndarray
    velocity: np.ndarray
    yaw: float
    next_target: int


ObservationSource = Callable[[], Observation]
_COS45 = math.cos(math.radians(45.0))
_COS100 = math.cos(math.radians(100.0))


class Pilot:
    """The human-operator model; implements :class:`drivers.sim.Operator`.

    ``observe`` returns the current true vehicle state (the harness binds it to the
    emulated vehicle); ``rng`` drives all noise of one trial. The simulated device's mass
    must include ``params.hand_mass_kg`` (see :meth:`device_mass`).
    """

    def __init__(
        self,
        params: PilotParams,
        route: Route,
        scene: Scene,
        observe: ObservationSource,
        rng: np.random.Generator,
        *,
        teleop: TeleopParams | None = None,
        springs: PaperSprings | None = None,
        update_period_s: float = 0.04,
        plane_height_m: float = 0.0,
    ) -> None:
        self.params = params
        self.route = route
        self.scene = scene
        self.observe = observe
        self.rng = rng
        self.teleop = teleop or TeleopParams()
        self.springs = springs if springs is not None else PaperSprings()
        self.update_period = float(update_period_s)
        self.plane_height = float(plane_height_m)
        self.profile = route.speed_profile(params.v_pref, params.a_lat, params.a_dec, params.target_speed)
        self._noise_decay = math.exp(-self.update_period / params.noise_tau_s)
        self._noise_gain = math.sqrt(1.0 - self._noise_decay**2)
        self.wall_reflex_gain = 1.5  # m/s of sideways command at zero perceived clearance
        self._hand_damping = 2.0 * params.hand_zeta * math.sqrt(params.hand_k * self.device_mass(params))
        self.reset()

    @staticmethod
    def device_mass(params: PilotParams, stylus_mass_kg: float = 0.045) -> float:
        """Stylus + hand point mass (kg) for :class:`drivers.sim.SimDevice` (Touch stylus ~45 g)."""
        return stylus_mass_kg + params.hand_mass_kg

    @property
    def hand_damping(self) -> float:
        """c_h = 2 zeta sqrt(k_h m) (N s/m)."""
        return self._hand_damping

    def reset(self) -> None:
        """Start of a trial."""
        self.t0: float | None = None
        self.next_update = 0.0
        self.intent = np.zeros(2)  # (x right, z towards operator) m, device frame
        self.noise_p = (0.0, 0.0)  # the perceived position's noise (m, north, east)
        self.buffer: deque[tuple[float, np.ndarray, np.ndarray, float, int]] = deque(maxlen=256)
        self.progress = 0
        self.lapse_until = -1.0
        self.lapses = 0
        self.lapse_time = 0.0
        # the response to force
        self.last_t: float | None = None
        self._last_stylus: tuple[Any, Any] | None = None
        self.cue: tuple[float, float] = (0.0, 0.0)  # the device's force beyond the known springs (N, device x, z)
        self.expected = (0.0, 0.0)  # the force the hand has come to expect (N)
        self.stiffening = 0.0  # extra stiffness, a fraction of hand_k
        self.correction = (0.0, 0.0)  # the pilot's push back against a distrusted cue (N)
        self._dt = math.nan
        self._a_expect = self._a_rise = self._a_relax = self._a_build = 0.0
        self.cues: deque[tuple[float, float, float]] = deque()
        self.trust = self.params.trust_initial
        self.distraction = 0.0  # 0..1: how much a needless cue holds the pilot's attention
        self.trust_sum = 0.0  # trust integrated over the attentive visual updates (s)
        self.trust_time = 0.0
        self.judged_s = 0.0  # time (s) a cue was felt and judged
        self.needless_s = 0.0  # of which the pilot's own view called it needless

    # -- perception
    def _perceive(self, t: float) -> tuple[np.ndarray, np.ndarray, float, int] | None:
        """Sample the view now (with noise) and return the percept of ``reaction_s`` ago."""
        p = self.params
        obs = self.observe()
        a = self._noise_decay
        vn, ve = float(obs.velocity[0]), float(obs.velocity[1])
        speed = math.hypot(vn, ve)
        z0, z1, z2, z3 = self.rng.standard_normal(4).tolist()
        # out of the camera's 90 deg field of view: motion not seen, position less certain
        in_view = speed < 0.2 or (math.cos(obs.yaw) * vn + math.sin(obs.yaw) * ve) >= _COS45 * speed
        sigma = (
            p.pos_noise_m * (1.0 if in_view else 3.0) * self._noise_gain * (1.0 + p.distraction_gain * self.distraction)
        )
        # the position noise is a first-order (AR(1)) process; Python floats, for speed
        noise_n, noise_e = self.noise_p
        noise_n, noise_e = a * noise_n + sigma * z0, a * noise_e + sigma * z1
        self.noise_p = (noise_n, noise_e)
        sv = p.vel_noise * speed + 0.05
        seen = np.array((float(obs.position[0]) + noise_n, float(obs.position[1]) + noise_e))
        self.buffer.append((t, seen, np.array((vn + sv * z2, ve + sv * z3)), obs.yaw, obs.next_target))
        target_time = t - p.reaction_s + 1e-9
        buf = self.buffer
        while len(buf) > 1 and buf[1][0] <= target_time:
            buf.popleft()
        first = buf[0]
        if first[0] > target_time:
            return None
        return first[1], first[2], first[3], first[4]

    # -- decision
    def _decide(self, t: float) -> None:
        p = self.params
        percept = self._perceive(t)
        if self.t0 is None:
            self.t0 = t
        if percept is None or t - self.t0 < p.start_delay_s:
            return
        if t < self.lapse_until:  # attention lapse: the hand keeps its posture
            self.lapse_time += self.update_period
            return
        z = self.rng.random(3)
        if z[0] < p.lapse_rate_per_min / 60.0 * self.update_period:
            duration = min(2.5, -p.lapse_mean_s * math.log(max(float(z[1]), 1e-12)))
            self.lapse_until = t + duration
            self.lapses += 1
            return
        pos, vel, yaw, k = percept
        route = self.route
        n_targets = len(route.target_index)
        if k >= n_targets:
            self.intent = np.zeros(2)
            return
        speed = math.hypot(float(vel[0]), float(vel[1]))
        clearance, normal = self.scene.nearest(pos)
        clearance -= self.scene.radius
        # route progress: search a window ahead of the last progress (never past the target)
        limit = route.target_index[k] + 1
        self.progress = route.project(pos, self.progress - 10, min(self.progress + 60, limit))
        i = self.progress
        ahead = max(p.lookahead_min_m, p.lookahead_s * speed)
        j = min(i + int(ahead / route.step), route.target_index[k])
        aim = route.points[j]
        dx, dy = float(aim[0] - pos[0]), float(aim[1] - pos[1])
        dist_aim = math.hypot(dx, dy)
        if dist_aim < 1e-3:
            nxt = route.points[min(j + 1, len(route.s) - 1)]
            dx, dy = float(nxt[0] - pos[0]), float(nxt[1] - pos[1])
            dist_aim = max(math.hypot(dx, dy), 1e-6)
        direction = np.array((dx / dist_aim, dy / dist_aim))
        v_des = float(self.profile[i])
        target_pos = route.points[route.target_index[k]]
        d_target = math.hypot(float(target_pos[0] - pos[0]), float(target_pos[1] - pos[1]))
        v_des = min(v_des, max(p.target_speed, d_target * 1.5))
        # time-to-contact guard on the wall ahead (perceived with 10 % noise)
        ray_error = 0.17 * (2.0 * float(z[2]) - 1.0)  # uniform, s.d. 10 %
        free = (self.scene.ray(pos, direction, 3.0) - self.scene.radius) * (1.0 + ray_error)
        v_des = min(v_des, max(0.2, free / p.ttc_s))
        command = direction * v_des
        self.judge_cue(pos, vel, command, yaw, clearance)
        # wall-avoid reflex from the perceived nearest wall
        if clearance < p.wall_reflex_m:
            command = command + normal * (self.wall_reflex_gain * (p.wall_reflex_m - clearance) / p.wall_reflex_m)
        self.intent = self._stylus_for(command, yaw)

    def judge_cue(self, pos: np.ndarray, vel: np.ndarray, command: np.ndarray, yaw: float, clearance_m: float) -> None:
        """Trust and attention, updated once per visual update from the pilot's own view. A
        cue is *warranted* when the view explains it: it opposes a motion (the vehicle's, or
        the one the pilot now commands) that would reach a surface within
        ``explain_horizon_s``, or the clearance is inside the pilot's own wall reflex
        (``wall_reflex_m``). A warranted cue raises trust (``trust_gain_per_s``); a
        *needless* one lowers it (``trust_loss_per_s``) and draws attention from the view
        (``distraction_*``). A cue weaker than ``notice_n`` is not judged."""
        p = self.params
        dt = self.update_period
        self.trust_sum += self.trust * dt
        self.trust_time += dt
        self.distraction *= math.exp(-dt / p.distraction_tau_s)
        cx, cz = float(self.cue[0]), float(self.cue[1])
        magnitude = math.hypot(cx, cz)
        if magnitude < p.notice_n:
            return
        self.judged_s += dt
        # the cue in the world: device x is body right, device -z body forward
        c, s = math.cos(yaw), math.sin(yaw)
        cue_world = np.array((-cz * c - cx * s, -cz * s + cx * c))
        warranted = clearance_m < p.wall_reflex_m
        for motion in (vel, command):
            if warranted:
                break
            speed = math.hypot(float(motion[0]), float(motion[1]))
            if speed < 0.1 or float(cue_world @ motion) > _COS100 * magnitude * speed:
                continue  # too slow, or the cue does not oppose it (by more than 100 deg)
            reach = self.scene.ray(pos, motion / speed, p.explain_horizon_s * speed + 0.5) - self.scene.radius
            warranted = reach < p.explain_horizon_s * speed
        if warranted:
            self.trust += (1.0 - self.trust) * (1.0 - math.exp(-p.trust_gain_per_s * dt))
        else:
            self.needless_s += dt
            self.trust *= math.exp(-p.trust_loss_per_s * dt)
            # a needless cue from a device the pilot distrusts sends its eyes to check the view
            self.distraction = max(self.distraction, 1.0 - self.trust)

    def _stylus_for(self, v_world: np.ndarray, yaw: float) -> np.ndarray:
        """Intended stylus (x, z) in m for a velocity command (m/s, world), with motor noise."""
        tp = self.teleop
        # on Python floats: the same arithmetic as on (2,) arrays, without their overhead
        body_f, body_r = world_to_body_floats(float(v_world[0]), float(v_world[1]), yaw)
        norm = math.hypot(body_f, body_r)
        if norm < 0.05:
            return np.zeros(2)
        speed = min(norm, tp.max_speed)
        radius = tp.dead_zone_m + speed * tp.gain_m_per_mps
        # the pilot has learnt to push against the device's light centring spring
        # (with the hand's stiffness of the moment: the pilot knows its own effort)
        k = self.hand_stiffness
        radius *= (k + self.springs.centring_stiffness) / k
        forward, right = body_f / norm * radius, body_r / norm * radius
        noise = self.params.motor_noise * radius
        z_right, z_forward = self.rng.standard_normal(2).tolist()
        return np.array((right + noise * z_right, -forward + noise * z_forward))

    # -- the Operator protocol
    def respond_to_force(self, state: StylusState) -> None:
        """Feel the cue (the rendered force less the springs the pilot knows) and update the
        co-contraction and the voluntary response, which yields to a trusted cue and pushes
        back against a distrusted one (exact first-order steps: the same at any rate)."""
        p = self.params
        t = state.t
        dt = 0.0 if self.last_t is None else max(t - self.last_t, 0.0)
        self.last_t = t
        # the device rendered its springs at the stylus state of the last period
        before = self._last_stylus or (state.position, state.velocity)
        self._last_stylus = (state.position, state.velocity)
        spring = self.springs.force(before[0], before[1])
        cx = state.rendered_force[0] - spring[0]
        cz = state.rendered_force[2] - spring[2]
        self.cue = (cx, cz)
        self.cues.append((t, cx, cz))
        if dt <= 0.0:
            return
        if dt != self._dt:  # the first-order step factors, once per period length
            self._dt = dt
            self._a_expect = 1.0 - math.exp(-dt / p.expectation_tau_s)
            self._a_rise = 1.0 - math.exp(-dt / p.cocontraction_rise_s)
            self._a_relax = 1.0 - math.exp(-dt / p.cocontraction_relax_s)
            self._a_build = 1.0 - math.exp(-dt / p.correction_build_s)
        # co-contraction: stiffer as the force departs from what the hand expects
        ex, ez = self.expected
        surprise = math.hypot(cx - ex, cz - ez)
        self.expected = (ex + self._a_expect * (cx - ex), ez + self._a_expect * (cz - ez))
        goal = p.cocontraction_gain * min(surprise / p.cocontraction_ref_n, 1.0)
        self.stiffening += (self._a_rise if goal > self.stiffening else self._a_relax) * (goal - self.stiffening)
        # the voluntary response to the cue felt correction_delay_s ago: along it as far as
        # trusted (compliance), against it as far as distrusted (correction)
        cues = self.cues
        then = t - p.correction_delay_s + 1e-9
        while len(cues) > 1 and cues[1][0] <= then:
            cues.popleft()
        first = cues[0]
        trust = self.trust
        gain = p.compliance_gain * trust - p.correction_gain * (1.0 - trust) if first[0] <= then else 0.0
        fx, fz = self.correction
        a = self._a_build
        self.correction = (fx + a * (gain * first[1] - fx), fz + a * (gain * first[2] - fz))

    @property
    def mean_trust(self) -> float:
        """Trust averaged over the trial's attentive visual updates (1 before any)."""
        return self.trust_sum / self.trust_time if self.trust_time > 0 else self.trust

    @property
    def hand_stiffness(self) -> float:
        """The hand's stiffness now (N/m): ``hand_k`` raised by co-contraction."""
        return self.params.hand_k * (1.0 + self.stiffening)

    def act(self, state: StylusState) -> HandAction:
        """Hand force (N, device frame) for this device period."""
        t = state.t
        self.respond_to_force(state)
        guard = 0
        while t + 1e-12 >= self.next_update and guard < 1000:
            self._decide(self.next_update)
            self.next_update += self.update_period
            guard += 1
        c_hand = self._hand_damping
        k = self.hand_stiffness
        c = c_hand * math.sqrt(1.0 + self.stiffening)  # the damping ratio is kept
        x, y, z = state.position
        vx, vy, vz = state.velocity
        intent = self.intent
        correction = self.correction
        fx = k * (float(intent[0]) - x) - c * vx + correction[0]
        fz = k * (float(intent[1]) - z) - c * vz + correction[1]
        fy = self.params.hand_k * (self.plane_height - y) - c_hand * vy
        return HandAction(force=(fx, fy, fz))
