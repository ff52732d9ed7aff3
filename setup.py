"""Package discovery, which pyproject.toml cannot express on its own: every package under facerig/ (found,
so a new subpackage is never forgotten), plus plugins/ and controllers/ under the import names
facerig_plugins and facerig_controllers, which cannot collide with other distributions.  Everything else
about the distribution is in pyproject.toml."""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["facerig", "facerig.*"]), "facerig_plugins", "facerig_controllers"],
    package_dir={"facerig": "facerig", "facerig_plugins": "plugins", "facerig_controllers": "controllers"},
)
