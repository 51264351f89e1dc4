from sb3_road.cql.cql import CQL
from sb3_road.cql.policies import CQLPolicy, MlpPolicy

__all__ = ["CQL", "CQLPolicy", "MlpPolicy"]
