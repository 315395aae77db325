"""Identification of the linear second-order model (section 6.3, eq. 6.2-6.4).

The model is the continuous transfer function without zeros

    X(s)/V(s) = b0 / (s^2 + a1 s + a0)        (eq. 6.3; eq. 6.4 is the same with m = kf kd / b0)

fitted by the output-error criterion (the simulation error, as MATLAB's tfest with Focus
"simulation"): the sum of squares of y - yhat, where yhat is the model's exact response to the
recorded input from rest. "Exact" means for the input's intersample behaviour: the continuous
state space (A, B) is discretised with the matrix exponential for a held input (ZOH, the rig's
DAC) or for an input that ramps linearly between samples (FOH, a triangle hold: smooth generator
signals), with nanocal.sim.discretise, and the recursion is run sample by sample (a compiled loop
of nanocal.sim.kernels).

The output is linear in b0, so b0 (and an optional constant output offset) is solved by linear
least squares for every (a1, a0) (variable projection, with the exact Golub-Pereyra Jacobian).
The nonlinear parameters are log(omega_n) and log(zeta) (a0 = omega_n^2, a1 = 2 zeta omega_n):
positive by construction and well scaled whatever the units of the data. The sensitivities
d yhat / d a1, d yhat / d a0 are simulated with the model (the Frechet derivative of the matrix
exponential gives the derivatives of the discrete matrices), so the Jacobian costs one pass over
the data, not finite differences of whole simulations. Initial values need no guesses: an
equation-error (ARX) fit of a discrete second-order model converted to continuous time, and the
peak of the empirical frequency response as a fallback; the candidate with the lower
simulation error is the start.

All passes over the data (simulation with sensitivities, the Gram sums, the residual) are compiled
loops; scipy.optimize.least_squares works on the compressed problem (a (p+1)-vector and matrix
with the same J^T J, J^T r and r^T r as the N residuals, so its steps are the same), which keeps
a fit of 300 000 samples well under a second even where BLAS calls on long vectors are slow.

The covariance of the estimates is sigma^2 (J^T J)^-1 with J the Jacobian of yhat with respect to
(b0, a1, a0[, offset]) at the optimum and sigma^2 the residual variance with the degrees-of-freedom
correction; it assumes white residuals (see ``residual_analysis``). ``covariance_coloured`` is the
sandwich (J^T J)^-1 J^T R J (J^T J)^-1 with R the residuals' estimated autocovariance, which stays
honest when the noise entered before the plant (the rig's amplifier noise) and is then several
times larger.

``fit_physical`` gives the same fit in the stage's terms, m = kf kd / b0, c = a1 m, k = a0 m, or,
with the stiffness kept (the thesis's "new model with original stiffness", section 6.3), m and c
estimated with k fixed.

A record that does not start at rest (cut mid-motion) is simulated from an estimated initial state,
as MATLAB's compare does: the output is y_forced(u, from rest) + O x0 with O the free response of
(position, velocity) (``free_response``), linear in x0. Whether a record starts at rest is decided
by nanocal.analysis.metrics.rest_test (a Wald test of the least-squares x0 against 0 that allows for
the residual's colour); a record at rest keeps the fit from rest. A working record that is not is
refitted with x0 as two more linear parameters of the variable projection (not with the stiffness
kept: then b0 = kf kd/m is tied to a0 = k/m; m and c are fitted from rest and the state is estimated
for the fit % and the residuals only).

``identify(record, model, validation)`` is the whole identification of a record: the fit, the
residual test, the check on a validation record and the model with the identified linear part,
as an :class:`IdentifyResult` (its ``to_dict()`` and ``figures()`` are what ``nanocal identify``
reports).

The package's modules: ``discrete`` (the exact discretisation and simulation of the transfer function),
``fit`` (the output-error fit and its results), ``residual`` (MATLAB resid's tests), ``record``
(``identify`` of a record and its result) and ``figures``.
"""

from nanocal.analysis.identify.discrete import (check_intersample, discrete_frequency_response, discretise,
                                                free_response, simulate_tf)
from nanocal.analysis.identify.figures import bode_band
from nanocal.analysis.identify.fit import (Fit, PhysicalFit, Undetermined, check_excitation, fit_physical,
                                          fit_second_order)
from nanocal.analysis.identify.record import (RESIDUAL_WARN_P, UNIT_SLIP_FACTOR, IdentifyResult, identify,
                                              initial_state_entry)
from nanocal.analysis.identify.residual import residual_analysis
from nanocal.analysis.metrics import fit_percent
from nanocal.sim.discretise import INTERSAMPLE

__all__ = ["INTERSAMPLE", "Fit", "IdentifyResult", "PhysicalFit", "check_excitation", "check_intersample",
           "discrete_frequency_response", "discretise", "fit_percent", "fit_physical", "fit_second_order",
           "free_response", "identify", "initial_state_entry", "residual_analysis", "simulate_tf", "bode_band",
           "UNIT_SLIP_FACTOR", "Undetermined", "RESIDUAL_WARN_P"]
