# The public names of virdo_est.dataset, for editors and type checkers; its __init__.py attaches them lazily from
# this file (lazy_loader.attach_stub: only `from .module import name` lines count).
from .build import BuildConfig as BuildConfig
from .build import make_dataset as make_dataset
from .fem import ElasticModel as ElasticModel
from .fem import Load as Load
from .fem import Solution as Solution
from .mesh import MeshConfig as MeshConfig
from .mesh import TetMesh as TetMesh
from .sdf import SdfConfig as SdfConfig
from .sdf import sample_sdf as sample_sdf
from .spec import ToolSpec as ToolSpec
from .spec import load_spec as load_spec
from .store import BCEntry as BCEntry
from .store import Dataset as Dataset
from .store import ObjectEntry as ObjectEntry
from .store import load_dataset as load_dataset
from .tools import BUILTIN_TOOLS as BUILTIN_TOOLS
from .tools import MATERIALS as MATERIALS
from .tools import Box as Box
from .tools import Material as Material
from .tools import Tool as Tool
from .tools import build_tool as build_tool
from .tools import cantilever_strip as cantilever_strip
from .tools import vertex_normals as vertex_normals
