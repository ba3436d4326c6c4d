"""Built-in synthetic driving scenes written in the nuScenes v1.0 table layout.

:func:`generate` is the entry point (the ``labelfactory synth`` command and the ``synthetic``
dataset kind call it). The modules, in data-flow order: :mod:`.catalog` (class sizes, densities,
official nuScenes vocabularies), :mod:`.road` (road, ground height field, ground map),
:mod:`.scene` (object layout and motion), :mod:`.shapes` / :mod:`.assets` / :mod:`.textures`
(object geometry and looks), :mod:`.lidar` (ray casting), :mod:`.cameras` (the rig),
:mod:`.render` (images), :mod:`.writer` (tables and files), :mod:`.generator` (the loop).
"""

from labelfactory.data.synthetic.generator import generate

__all__ = ["generate"]
