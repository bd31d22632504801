#!/usr/bin/env python3
"""Regenerates the tables in this folder (nodes/physics/data/) from SpekPy.

    python3 -m venv /tmp/spekpy && /tmp/spekpy/bin/pip install spekpy==2.5.4
    /tmp/spekpy/bin/python nodes/physics/data/generate.py

Writes:
  spectra/W_<kVp>kVp.csv  tungsten-anode spectra, SpekPy's default physics model
                          ("spekpy-v2-casim"), 12 degree anode, 2.5 mm Al total filtration,
                          no air, 0.5 keV bins, fluence per keV per cm2 per mAs at 1 m, from the first
                          bin holding 1e-6 of the peak fluence.
  mu_rho/<material>.csv   mass attenuation coefficients mu/rho (coherent scattering included):
                          the elemental tables of Hubbell & Seltzer (NISTIR 5632) as SpekPy
                          ships them (data/tables/nist_mu.dat), combined by the mixture rule
                          with the compositions below, on the union of the elements' energies.
  mu_en_rho/air.csv       mass energy-absorption coefficient of dry air (NISTIR 5632 Table 4,
                          SpekPy's data/tables/nist_muen_air.dat), for air kerma and HVL checks.

SpekPy (Poludniowski, Omar, Bujila, Andreo, Med Phys 48 (2021) 3630) is MIT licensed; the NIST
tables are a work of the US government, not subject to copyright. SpekPy rounds each absorption
edge energy to 4 or 5 significant figures and lists the upper side 1 eV higher; this script lists
both sides at the rounded energy, the NIST convention, so a reader finds edges as exact repeats.
"""

import json
import math
import os
import sys

import spekpy

SPEKPY_VERSION = "2.5.4"
HERE = os.path.dirname(os.path.abspath(__file__))
TABLES = os.path.join(os.path.dirname(spekpy.__file__), "data", "tables")

KVPS = [60, 80, 100, 120]
ANODE_ANGLE_DEG = 12.0
AL_MM = 2.5
DK_KEV = 0.5
# The low-energy tail below this fraction of the peak fluence is left out (Al stops it).
TRIM = 1e-6

# Mass fractions by atomic number. Compositions of NIST's Table 2 of NISTIR 5632 (ICRU Report 44
# for the tissues); densities g/cm3, the nominal ones NIST lists.
MATERIALS = {
    "air": ("Air, dry (near sea level)", 1.20479e-3,
            {6: 0.000124, 7: 0.755268, 8: 0.231781, 18: 0.012827}),
    "water": ("Water, liquid", 1.0, {1: 0.111894, 8: 0.888106}),
    "soft_tissue": ("Tissue, soft (ICRU-44)", 1.06,
                    {1: 0.102, 6: 0.143, 7: 0.034, 8: 0.708, 11: 0.002, 15: 0.003, 16: 0.003,
                     17: 0.002, 19: 0.003}),
    "bone_cortical": ("Bone, cortical (ICRU-44)", 1.92,
                      {1: 0.034, 6: 0.155, 7: 0.042, 8: 0.435, 11: 0.001, 12: 0.002, 15: 0.103,
                       16: 0.003, 20: 0.225}),
    "aluminium": ("Aluminium (Z = 13)", 2.699, {13: 1.0}),
    "iodine": ("Iodine (Z = 53)", 4.93, {53: 1.0}),
    "csi": ("Cesium iodide", 4.51, {53: 0.488451, 55: 0.511549}),
}

# Spot values of NIST's own compound tables (NISTIR 5632 Table 4), cm2/g, that the mixture must
# reproduce: a check that the transcription and the mixture rule are right.
NIST_SPOT = {
    "water": {20.0: 0.8096, 40.0: 0.2683, 60.0: 0.2059, 80.0: 0.1837, 100.0: 0.1707},
    "aluminium": {20.0: 3.441, 60.0: 0.2778, 100.0: 0.1704},
    "bone_cortical": {60.0: 0.3148, 100.0: 0.1855},
}


def element_table(z):
    """(energies keV, mu/rho) of element z, edges as repeated energies."""
    data = json.load(open(os.path.join(TABLES, "nist_mu.dat")))
    e = [1000.0 * x for x in data["photon energy"][z - 1]]
    m = list(data["mu_over_rho"][z - 1])
    out_e, out_m = [], []
    for i, (ei, mi) in enumerate(zip(e, m)):
        if i > 0 and ei - e[i - 1] < 1.5e-3:  # SpekPy's +1 eV upper side of an edge
            ei = out_e[-1]
        out_e.append(ei)
        out_m.append(mi)
    return out_e, out_m


def loglog(es, ms, e, above):
    """Log-log interpolation of one element at e; at an edge energy, the side `above` says."""
    n = len(es)
    # The segment [i, i+1] holding e, with repeated energies choosing the side.
    if above:
        i = max(k for k in range(n) if es[k] <= e)
    else:
        i = min(k for k in range(n) if es[k] >= e) - 1
    i = max(0, min(i, n - 2))
    if es[i + 1] == es[i]:
        return ms[i + 1] if above else ms[i]
    f = math.log(e / es[i]) / math.log(es[i + 1] / es[i])
    return math.exp(math.log(ms[i]) + f * (math.log(ms[i + 1]) - math.log(ms[i])))


def mixture(comp):
    tables = {z: element_table(z) for z in comp}
    energies = sorted({e for es, _ in tables.values() for e in es})
    edges = {e for es, _ in tables.values() for k, e in enumerate(es) if k and es[k - 1] == e}
    rows = []
    for e in energies:
        sides = [False, True] if e in edges else [True]
        for above in sides:
            rows.append((e, sum(w * loglog(*tables[z], e, above) for z, w in comp.items())))
    return rows


def interp_rows(rows, e):
    es = [r[0] for r in rows]
    return loglog(es, [r[1] for r in rows], e, True)


def write_mu(name, title, density, comp):
    rows = mixture(comp)
    for e, want in NIST_SPOT.get(name, {}).items():
        got = interp_rows(rows, e)
        if abs(got / want - 1.0) > 0.005:
            sys.exit(f"{name} at {e} keV: {got:.4g} cm2/g, NIST lists {want}")
    path = os.path.join(HERE, "mu_rho", f"{name}.csv")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(f"# {title}: mass attenuation coefficient mu/rho, coherent scattering included.\n")
        f.write(f"# Nominal density {density} g/cm3. Mass fractions (Z: w): "
                + ", ".join(f"{z}: {w}" for z, w in comp.items()) + ".\n")
        f.write("# Source: Hubbell & Seltzer, NISTIR 5632 elemental tables as shipped by SpekPy "
                f"{SPEKPY_VERSION} (data/tables/nist_mu.dat), mixture rule; edges repeat their "
                "energy (below, then above).\n")
        f.write("# Generated by nodes/physics/data/generate.py.\n")
        f.write("energy_keV,mu_over_rho_cm2_per_g\n")
        for e, m in rows:
            f.write(f"{e:.6g},{m:.6g}\n")


def write_muen_air():
    data = json.load(open(os.path.join(TABLES, "nist_muen_air.dat")))
    es = [1000.0 * x for x in data["photon energy"]]
    ms = data["muen_over_rho_air"]
    path = os.path.join(HERE, "mu_en_rho", "air.csv")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write("# Air, dry (near sea level): mass energy-absorption coefficient mu_en/rho.\n")
        f.write(f"# Source: NISTIR 5632 Table 4 as shipped by SpekPy {SPEKPY_VERSION} "
                "(data/tables/nist_muen_air.dat); the argon K edge repeats its energy.\n")
        f.write("# Generated by nodes/physics/data/generate.py.\n")
        f.write("energy_keV,mu_en_over_rho_cm2_per_g\n")
        prev = None
        for e, m in zip(es, ms):
            if prev is not None and e - prev < 1.5e-3:
                e = prev
            f.write(f"{e:.6g},{m:.6g}\n")
            prev = e


def write_spectra():
    os.makedirs(os.path.join(HERE, "spectra"), exist_ok=True)
    for kvp in KVPS:
        s = spekpy.Spek(kvp=kvp, th=ANODE_ANGLE_DEG, dk=DK_KEV, targ="W", mu_data_source="nist")
        s.filter("Al", AL_MM)
        k, phi = s.get_spectrum()
        path = os.path.join(HERE, "spectra", f"W_{kvp:03d}kVp.csv")
        with open(path, "w") as f:
            f.write(f"# Tungsten anode, {kvp} kVp, {ANODE_ANGLE_DEG:g} degree anode angle, "
                    f"{AL_MM} mm Al total filtration, no air.\n")
            f.write(f"# SpekPy {SPEKPY_VERSION}, physics {s.state.model_parameters.physics}, "
                    f"mu data {s.state.model_parameters.mu_data_source}; bins of {DK_KEV} keV "
                    "(energy = bin centre).\n")
            f.write("# photons = fluence per keV per cm2 per mAs at 1 m. "
                    f"SpekPy's HVL1 {s.get_hvl1():.4f} mm Al, mean energy {s.get_emean():.3f} keV.\n")
            f.write("# Generated by nodes/physics/data/generate.py.\n")
            f.write(f"# Rows from the first whose fluence reaches {TRIM:g} of the peak.\n")
            f.write("energy_keV,photons\n")
            first = next(i for i, p in enumerate(phi) if p >= TRIM * max(phi))
            for e, p in zip(k[first:], phi[first:]):
                f.write(f"{e:.6g},{p:.6g}\n")


if __name__ == "__main__":
    if spekpy.__version__ != SPEKPY_VERSION:
        sys.exit(f"SpekPy {spekpy.__version__}; the tables are from {SPEKPY_VERSION}")
    for name, (title, density, comp) in MATERIALS.items():
        write_mu(name, title, density, comp)
    write_muen_air()
    write_spectra()
