"""tmpl: find an untextured industrial part from its CAD model and estimate its pose with several cameras.

Stages (one module each, data flowing one way)::

    cad -> viewsphere -> render -> features -> templates (HDF5) -> match -> pose -> detect
    workspace + formats -> estimation (kalman, quat_ukf, estimators, fusion)

Heavy dependencies (pyrender, numba, OpenCV) load only in the modules that need them, so that
``import tmpl`` and ``tmpl fuse`` stay light.
"""

__version__ = "0.1.0"
