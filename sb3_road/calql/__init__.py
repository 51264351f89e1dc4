from sb3_road.calql.calql import CalQL
from sb3_road.cql.policies import CQLPolicy, MlpPolicy

__all__ = ["CQLPolicy", "CalQL", "MlpPolicy"]
