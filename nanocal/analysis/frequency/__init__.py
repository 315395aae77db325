"""Frequency responses from records (chapter 6): H1 estimates with coherence, resonances, the
model's predicted response, and the analyses of a swept-sine (chirp) and a PRBS record.

Plain functions over arrays and Records; spectra by scipy.signal (Welch averaging, Hann window).
``analyse_chirp`` and ``analyse_prbs`` return result objects (``.to_dict()``, ``.figures()``);
the commands ``chirp-test`` and ``prbs-test`` word their findings and write the reports.

Loops
- chirp, open loop: the command voltage u = amplitude [V] * chirp; FRF position/voltage [m/V].
- chirp, closed loop (as Fig. 6.2): the reference x_ref = amplitude [m] * chirp run through the
  controller of Fig. 4.5; FRF position/reference [m/m] (the closed loop), and the plant
  position/voltage [m/V] by the indirect (joint input-output) estimate G = H_{r->y} / H_{r->u},
  which the feedback does not bias (H1 of u -> y in closed loop tends to -1/C where noise
  dominates). The resonances reported are the plant's; the peaks of the closed loop (shifted by
  the controller) are listed too.
- PRBS: open loop only (section 6.3 collected it "in a completely open-loop and control-free manner").

Estimators
- chirp: Welch H1 (Hann, 50 % overlap) with segments of about an eighth of the record, 2 to 8 s
  (at most a quarter), sized so that the segments tile the record exactly (scipy's Welch drops
  a trailing partial segment: the end of the sweep would lose its input energy and give
  spurious peaks). Long segments matter more than a narrow swept band per segment: a segment
  much longer than the stage's memory (1/(zeta w) = 0.16 s for the main mode) keeps the
  response of the sweep inside the segment that excited it, so the coherence at the resonance
  stays high (0.97 at 10 Hz/s with 2.5 s segments, 0.65 with 1 s ones); the resolution 1/L is
  0.125 Hz at the thesis's 1 Hz/s. One bin at each end of the swept band is not searched.
- PRBS: periodic H1 on the spectral lines k/T_p of the maximum-length sequence, averaged over
  the periods after the first (the first holds the start-up transient); the record must hold
  whole periods. Coherence is then the scatter over the periods (needs >= 3 periods in all).
  Otherwise Welch with one-period segments.

Resonance search (detect_resonances) is restricted to bins where (i) the input has energy (its
PSD within 10 dB of its maximum: below that the output is noise over a tiny input), (ii) the
band of (i) above and (iii) the coherence is >= 0.8; peaks need 3 dB prominence. Why these:
the random error of |H1| is sqrt(1 - g^2) / (|g| sqrt(2 n_d)) (Bendat & Piersol), i.e. about
0.6 dB at g^2 = 0.8 with n_d = 7 averages, so a 3 dB bump is ~5 sigma; a lightly damped mode
(zeta < 0.1) stands out by far more (the 107 Hz mode of weight 0.05 by ~8 dB, the main mode by
~25 dB). Candidates whose neighbourhood (+-2 bins) touches a masked bin, or that are not a
local maximum of the unmasked |H|, are dropped: find_resonances fills masked bins with the
lowest level, which turns the rising edge of a good band into a false "peak".

Encoder speed (eq. 6.1). A sine x = dx sin(2 pi f t) has the PEAK speed 2 pi f dx; eq. 6.1's
4 dx f is the MEAN speed over a quarter period (dx in T/4), 2/pi of the peak. The encoder
loses counts when the instantaneous speed exceeds 0.135 m/s, so the check uses the peak speed;
the eq. 6.1 figure is reported beside it. Its frequency limit 0.135/(4 dx) (Fig. 6.6) is
pi/2 = 1.57 times too optimistic.

The package's modules: ``estimates``, ``model``, ``params``, ``chirp``, ``prbs``, ``figures``.
"""

from nanocal.analysis.frequency.chirp import ChirpResult, analyse_chirp, chirp_test, closed_loop_chirp
from nanocal.analysis.frequency.estimates import (MIN_PROMINENCE_DB, MIN_COHERENCE, INPUT_ENERGY_DB, OUTPUT_SNR_DB,
                                                  ALIAS_WARN_FRACTION, CHIRP_SEGMENT_FRACTION, CHIRP_SEGMENT_MIN_S,
                                                  CHIRP_SEGMENT_MAX_S, LOW_COHERENCE_WARN_FRACTION, LINEAR_RANGE_M,
                                                  MAX_CLOSED_AMPLITUDE_M, DEFAULT_CLOSED_AMPLITUDE_M,
                                                  DEFAULT_OPEN_AMPLITUDE_V)
from nanocal.analysis.frequency.estimates import (CoherenceGap, Estimate, FRF, Harmonic, Resonance, chirp_estimate,
                                                  chirp_segment_s, detect_resonances, find_resonances, h1_estimate,
                                                  harmonic_pairs, indirect_estimate, low_coherence,
                                                  periodic_estimate, resonance_rows, welch_estimate)
from nanocal.analysis.frequency.figures import chirp_time_figure, frf_figure, prbs_time_figure
from nanocal.analysis.frequency.model import (SpeedCheck, encoder_speeds, model_effects_response,
                                              model_linear_response, predicted_speed_check, public_speeds,
                                              speed_check)
from nanocal.analysis.frequency.params import (RecordChecks, Sweep, alias_risk, check_nyquist, check_prbs_options,
                                               chirp_amplitude, chirp_sweep, half_range, prbs_amplitude,
                                               prbs_samples_per_bit, record_checks)
from nanocal.analysis.frequency.prbs import PrbsResult, analyse_prbs, prbs_test

__all__ = ["MIN_PROMINENCE_DB", "MIN_COHERENCE", "INPUT_ENERGY_DB", "OUTPUT_SNR_DB", "ALIAS_WARN_FRACTION", "CHIRP_SEGMENT_FRACTION", "CHIRP_SEGMENT_MIN_S", "CHIRP_SEGMENT_MAX_S", "LOW_COHERENCE_WARN_FRACTION", "LINEAR_RANGE_M", "MAX_CLOSED_AMPLITUDE_M", "DEFAULT_CLOSED_AMPLITUDE_M", "DEFAULT_OPEN_AMPLITUDE_V",
           "FRF", "h1_estimate", "Resonance", "find_resonances", "Estimate", "chirp_segment_s", "chirp_estimate",
           "indirect_estimate", "periodic_estimate", "welch_estimate", "detect_resonances", "resonance_rows",
           "CoherenceGap", "low_coherence", "Harmonic", "harmonic_pairs", "model_linear_response",
           "model_effects_response", "encoder_speeds", "public_speeds", "SpeedCheck", "speed_check",
           "predicted_speed_check", "Sweep", "chirp_sweep", "check_nyquist", "alias_risk", "chirp_amplitude",
           "check_prbs_options", "prbs_amplitude", "prbs_samples_per_bit", "RecordChecks", "record_checks",
           "half_range", "ChirpResult", "analyse_chirp", "closed_loop_chirp", "chirp_test", "PrbsResult",
           "analyse_prbs", "prbs_test", "chirp_time_figure", "frf_figure", "prbs_time_figure"]
