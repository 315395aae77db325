"""Diagnosis: where do the model and the measurements disagree, which effect is missing, and how
much does adding it close the gap (the workflow the thesis did by hand in chapters 5 and 6).

1. The model is simulated with each record's measured input (ideal instruments: the record already
   holds the DAC's and the encoder's quantisation) and the gap is measured (fit %).
2. The gap is located: by frequency (residual spectrum), by position and direction (residual
   force against x), by velocity sign and by time. These figures are the evidence in the report
   and give each candidate its starting values.
3. Each record is cut into ten blocks; blocks 3, 6 and 9 are held out (30 %, spread over the
   record, so that the held-out part sees the small and the large motion alike). Every effect of
   the vocabulary is fitted together with the linear parameters (m, c, k) by simulation error on the
   training blocks: first screened on short windows spread over the whole training part (each
   simulated from a state estimated from the data), then the best refitted on all the training
   samples, each record simulated from rest over its whole length (a record that does not start at rest,
   by the test of nanocal.analysis.metrics.rest_test with the model as given, from an initial state
   estimated for each model, as MATLAB's compare does: fit % before and after, every candidate).
4. One noise model for all candidates of an iteration: an AR model of the residual of the best
   refitted candidate. Every candidate and the current model are judged with that same filter
   (prediction-error criterion): BIC = N ln(innovation RSS / N) + p ln N on the training blocks and
   the log-likelihood gain on the held-out blocks. An effect is accepted when it lowers the BIC by
   more than MIN_BIC_GAIN, raises the held-out log-likelihood by more than MIN_HELD_OUT_GAIN, its
   own parameter lies beyond SIGNIFICANCE standard deviations of zero (the sandwich covariance of
   the output-error estimate under that noise model; e.g. k+ - k- for asymmetry, a mode's weight),
   and it raises the held-out fit by at least MIN_FIT_GAIN points (a size that matters).
5. The winner is added, every added effect and m, c, k are refitted together, and the loop repeats
   until no candidate passes: then `[]` means the remaining residual is what the data cannot tell
   from noise.
`linear_mismatch` is the answer when re-fitting m, c and k alone closes the gap; it updates the
model's linear part (it is not stored as an effect, since the model then is right).

``diagnose(records, model)`` runs it and returns a :class:`DiagnoseResult` (``.effects``, ``.model``,
``.fit_percent``, ``.remaining``, ``.to_dict()``, ``.figures()``).

The package follows those steps: ``data`` (segments, held-out blocks, initial states), ``noise`` (the AR
model, the sandwich covariance), ``evidence`` (residual spectrum, force maps), ``candidates`` (built from
the effect modules of ``nanocal.effects``, one module per effect, with the toolkit ``KIT``), ``criterion``
(BIC, held-out gain, sigma, materiality), ``fit`` (windows, refits), ``disturbance`` (a drift of the measured
position, fitted per record: in the records, not the stage), ``remains`` (what remains),
``search`` (the loop) and ``result``. An effect is defined once, in its module of ``nanocal.effects``;
nothing here names one except ``linear_mismatch``, the diagnosis's simplest explanation.
"""

from __future__ import annotations

from nanocal.analysis.diagnose.candidates import (
    CANDIDATES, KIT, LINEAR, Candidate, equation_error_base, missing_candidates, term_candidates,
)
from nanocal.analysis.diagnose.criterion import (
    LINEAR_TOLERANCE, MIN_BIC_GAIN, MIN_FIT_GAIN, MIN_HELD_OUT_GAIN, SIGNIFICANCE,
)
from nanocal.analysis.diagnose.data import (
    HELD_OUT_BLOCKS, N_BLOCKS, TRAIN_FRACTION, Segment, held_out_mask, runs_of, segments_from_records,
    simulate,
)
from nanocal.analysis.diagnose.evidence import Evidence, gather_evidence
from nanocal.analysis.diagnose.fit import N_WINDOWS, CandidateFit, model_fit_percent
from nanocal.analysis.diagnose.noise import NoiseModel, sandwich_covariance
from nanocal.analysis.diagnose.remains import remaining
from nanocal.analysis.diagnose.result import DiagnoseResult
from nanocal.analysis.diagnose.search import check_options, check_record, diagnose, responds
from nanocal.analysis.metrics import fit_percent


__all__ = ["DiagnoseResult", "diagnose", "check_options", "check_record", "responds", "model_fit_percent",
           "fit_percent", "simulate", "Segment", "segments_from_records", "held_out_mask", "runs_of", "NoiseModel",
           "sandwich_covariance", "Evidence", "gather_evidence", "Candidate", "CandidateFit", "missing_candidates",
           "CANDIDATES", "KIT", "LINEAR", "HELD_OUT_BLOCKS", "N_BLOCKS", "TRAIN_FRACTION", "term_candidates",
           "remaining", "equation_error_base", "MIN_BIC_GAIN", "MIN_HELD_OUT_GAIN", "MIN_FIT_GAIN", "SIGNIFICANCE",
           "LINEAR_TOLERANCE", "N_WINDOWS"]
