"""Build of cosim's one optional compiled part (everything else is in pyproject.toml).

``cosim.network._philox`` evaluates Philox4x64-10 at arbitrary stream indices
(docs/model.md section 3.4). It is optional: where no C compiler is found the
install goes on without it and cosim draws the very same words in numpy,
only slower.
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("cosim.network._philox", ["cosim/network/_philox.c"],
                             optional=True)])
