"""The eight methods the paper compares against (sect. 5.2), as small online estimators.

Each module keeps its method's core idea on our simulated sensors and says, in its docstring,
what was kept and what was adapted. All of them give a covariance per pose (NEES is defined),
are deterministic, and never read ground truth.
"""

from gpc_server.methods.baselines.ccm_slam import ccm_slam
from gpc_server.methods.baselines.cdc_cl import CdcCl
from gpc_server.methods.baselines.gnss_dcl import GnssDcl
from gpc_server.methods.baselines.mas_rdi import MasRdi
from gpc_server.methods.baselines.ms_ae_cl import MsAeCl
from gpc_server.methods.baselines.si_lot import SiLot
from gpc_server.methods.baselines.uwb_cl import UwbCl
from gpc_server.methods.baselines.vio_uwb_clsr import VioUwbClsr

# paper row label -> registry name, in the paper's order (Table 1)
PAPER_NAMES: dict[str, str] = {
    "3DMA-GNSS-DCL": "3dma-gnss-dcl",
    "MS/AE-CL": "ms-ae-cl",
    "SI-LoT": "si-lot",
    "CCM-SLAM": "ccm-slam",
    "UWB-CL": "uwb-cl",
    "CDC-CL": "cdc-cl",
    "VIO-UWB-CLSR": "vio-uwb-clsr",
    "MAS-RDI": "mas-rdi",
}

__all__ = [
    "PAPER_NAMES",
    "CdcCl",
    "GnssDcl",
    "MasRdi",
    "MsAeCl",
    "SiLot",
    "UwbCl",
    "VioUwbClsr",
    "ccm_slam",
]
