"""QGFS (paper section "Query-based Generalizable Feature Splatting"): the multi-view encoder
Omega, the query decoder with its Gaussian heads, and the losses."""

from qsgf.model.qgfs import QGFS, QGFSConfig, Views

__all__ = ["QGFS", "QGFSConfig", "Views"]
