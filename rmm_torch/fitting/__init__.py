"""Use a learned model: fit it to new faces, registered meshes (:func:`fit_registered`) and raw scans
(:func:`fit_scan`), and recombine what was fitted (:func:`transfer_expression`, :func:`retarget`).

Both fits minimise, over the coefficients (and a pose), a data term plus a Gaussian prior:

    E = sum (data residuals)^2 / noise^2 + prior_weight * (|(w_id - mu_id) / s_id|^2 + |(w_exp - mu_exp) / s_exp|^2)

mu, s the mean and standard deviation of the model's training coefficients per component
(:meth:`MultilinearModel.coefficient_distribution`; the HOSVD puts each component's share of the
variance, ``var_id`` / ``var_exp``, into the core, so the coefficients themselves all have a spread
of about 1/sqrt(d)). ``prior_weight`` = 1 is the Bayesian posterior for independent Gaussian noise of
``noise`` mm per coordinate; neighbouring vertices' residuals are not independent, so a larger
weight is often better for partial data.

The model is bilinear: with w_exp fixed, shapes are linear in w_id and the reverse. The registered
fit alternates exact solves of the two modes in the core's Gram space (O((m2 m3)^2) each,
independent of n; 0.08 s per Surrey-model face at m2 = 30, m3 = 7, n = 3448) from several starts
(the problem has local minima), and finishes a pose with joint Levenberg-Marquardt steps. The scan
fit takes one joint Levenberg-Marquardt step (coefficients and pose; O(k P^2) for k accepted
correspondences, P = m2 + m3 + 6) per round of correspondences.

- :mod:`.common`: the fit's result and the Levenberg-Marquardt machinery both fits share;
- :mod:`.registered`: :func:`fit_registered`;
- :mod:`.scan`: :func:`fit_scan` and the nearest-neighbour baseline :func:`fit_scan_nearest`;
- :mod:`.recombine`: :func:`transfer_expression`, :func:`retarget`.
"""
from .common import POSES, Fit
from .recombine import retarget, transfer_expression
from .registered import fit_registered
from .scan import fit_scan, fit_scan_nearest

__all__ = ["POSES", "Fit", "retarget", "transfer_expression", "fit_registered", "fit_scan", "fit_scan_nearest"]
