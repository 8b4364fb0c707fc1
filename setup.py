"""Package discovery (the rest of the metadata is in pyproject.toml).

``configs/`` stays at the top of the repository, where users look for presets, and ships as the
package ``pipeline.configs``, so an installed ``dfd`` has its defaults without a source checkout.
"""

from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["pipeline*", "kernels*", "benchmarks*"])
    + ["pipeline.configs"],
    package_dir={"pipeline.configs": "configs"},
)
