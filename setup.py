"""Build of cosim's one optional compiled part (everything else is in pyproject.toml).

``_cosim_philox`` (source ``cosim/network/_philox.c``) evaluates Philox4x64-10 at
arbitrary stream indices (docs/model.md section 3.4). It is optional: where no C
compiler is found the install goes on without it and cosim draws the very same
words in numpy, only slower. It is a top-level module, not one inside ``cosim``: run
from a clone (``python -m pytest``, ``python -m cosim``), the clone's own ``cosim``
package comes first on ``sys.path`` and holds no compiled file, and the installed
module is still found.
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("_cosim_philox", ["cosim/network/_philox.c"],
                             optional=True)])
