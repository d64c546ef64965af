"""The rltrain SDK: submit training jobs, follow them live, and act with the trained policy.

    from rltrain import Client
    client = Client("http://127.0.0.1:8000")
    job = client.submit(agent="q_learning", env="GridWorld-v0", total_episodes=1000, seed=0)
    for event in client.events(job.id):
        ...
    policy = client.load_policy(job.id)
    action = policy.act(observation)

Errors are typed (see ``rltrain._errors`` for the tree), all under ``RLTrainError``. The checkpoint
file format (``rltrain.checkpoint``), the numpy policy (``rltrain.policy``) and where files live on
this machine (``rltrain.paths``) are public modules.
"""

from rltrain._async_client import AsyncClient
from rltrain._client import Client
from rltrain._errors import (
    APIError,
    BadRequest,
    Conflict,
    MissingExtra,
    NotFound,
    PayloadTooLarge,
    RateLimited,
    RLTrainError,
    ServerError,
    Timeout,
    TransportError,
    Unauthorized,
    ValidationFailed,
)
from rltrain._models import (
    AgentInfo,
    Checkpoint,
    Curve,
    EnvInfo,
    Event,
    FinalTable,
    Group,
    GroupPage,
    Health,
    Job,
    JobFields,
    JobPage,
    Metric,
    PolicyTable,
    ResumeInfo,
    SeedResult,
    Summary,
    Sweep,
    SweepPage,
    Trial,
)
from rltrain.checkpoint import CheckpointFormatError, read_checkpoint
from rltrain.policy import Policy

__all__ = [
    "APIError",
    "AgentInfo",
    "AsyncClient",
    "BadRequest",
    "Checkpoint",
    "CheckpointFormatError",
    "Client",
    "Conflict",
    "Curve",
    "EnvInfo",
    "Event",
    "FinalTable",
    "Group",
    "GroupPage",
    "Health",
    "Job",
    "JobFields",
    "JobPage",
    "Metric",
    "MissingExtra",
    "NotFound",
    "PayloadTooLarge",
    "Policy",
    "PolicyTable",
    "RLTrainError",
    "RateLimited",
    "ResumeInfo",
    "SeedResult",
    "ServerError",
    "Summary",
    "Sweep",
    "SweepPage",
    "Timeout",
    "TransportError",
    "Trial",
    "Unauthorized",
    "ValidationFailed",
    "read_checkpoint",
]

__version__ = "0.1.0"
