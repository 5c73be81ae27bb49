"""QGFS (paper section "Query-based Generalizable Feature Splatting"): the multi-view encoder
Omega (`encoder`), the query decoder with its Gaussian heads (`decoder`), the model that joins
them with the renderer (`qgfs`), the losses (`losses`, `objective`) and `Views`, the posed
RGBD input of every scene encoder (`views`)."""

from qsgf.model.qgfs import QGFS, QGFSConfig
from qsgf.model.views import Views

__all__ = ["QGFS", "QGFSConfig", "Views"]
