"""epvajax: a differentiable JAX simulator of electro-pneumatic valve actuators (EPVA).

float64 is enabled on import (``jax_enable_x64``): the pneumatic model is stiff and its
gradients turn to NaN in float32. Importing epvajax therefore changes JAX's global default
dtype to float64 for the whole process; this is deliberate and documented in the README.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from . import _units as units  # noqa: E402
from ._errors import EpvaError as EpvaError  # noqa: E402
from ._operating import Drive as Drive  # noqa: E402
from ._operating import OperatingPoint as OperatingPoint  # noqa: E402
from ._operating import stack_drives as stack_drives  # noqa: E402
from ._params import PARAM_INFO as PARAM_INFO  # noqa: E402
from ._params import PARAM_NAMES as PARAM_NAMES  # noqa: E402
from ._params import PRESETS as PRESETS  # noqa: E402
from ._params import Params as Params  # noqa: E402
from ._params import default_params as default_params  # noqa: E402
from ._params import get_param as get_param  # noqa: E402
from ._params import params_from_dict as params_from_dict  # noqa: E402
from ._params import params_to_dict as params_to_dict  # noqa: E402
from ._params import replace_params as replace_params  # noqa: E402

__version__ = "0.1.0"
