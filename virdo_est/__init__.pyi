# The public names of virdo_est, for editors and type checkers; virdo_est/__init__.py attaches them lazily from
# this file (lazy_loader.attach_stub: only `from .module import name` lines count).
from .dataset import load_dataset as load_dataset
from .estimator import Estimator as Estimator
from .estimator import EstimatorConfig as EstimatorConfig
from .estimator import latent_prior_from_dataset as latent_prior_from_dataset
from .model import ModelConfig as ModelConfig
from .model import VirdoModel as VirdoModel
from .model.io import load_model as load_model
from .model.io import save_model as save_model
from .records import EstimateStatus as EstimateStatus
from .records import ShapeEstimate as ShapeEstimate

__version__: str
