"""Dust and gas opacity laws (cm^2/g)."""
import numpy as np

BOWEN_KAPPA_MAX = 2.7991  # cm^2/g, PHANTOM's default kappa_max for Bowen dust
BOWEN_T_COND = 1500.0     # K, condensation temperature (thesis §4.1)
BOWEN_DELTA = 60.0        # K, width of the condensation transition (thesis §4.1)
KAPPA_GAS = 2.0e-4        # cm^2/g, gas opacity floor


def bowen_kappa(temperature, kappa_max=BOWEN_KAPPA_MAX, t_cond=BOWEN_T_COND, delta=BOWEN_DELTA, kappa_gas=KAPPA_GAS):
    """Bowen opacity ``kappa_max / (1 + exp((T - Tcond)/delta)) + kappa_gas`` in cm^2/g (thesis eq. 2.45).

    ``temperature`` in K (scalar or array). Overflow-safe for any T: the logistic is evaluated
    as ``exp(-x)/(1+exp(-x))`` where ``x > 0``.
    """
    t = np.asarray(temperature, dtype=np.float64)
    x = (t - t_cond) / delta
    with np.errstate(over="ignore", under="ignore"):
        e = np.exp(-np.abs(x))
    logistic = np.where(x > 0, e / (1.0 + e), 1.0 / (1.0 + e))
    out = kappa_max * logistic + kappa_gas
    return out if out.ndim else float(out)
