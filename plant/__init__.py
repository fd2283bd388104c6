"""The plant process's model: true robot states (1), measurements (3) and injected faults."""

from fdir.plant.dynamics import Plant, PlantError
from fdir.plant.faults import (
    FaultError,
    FaultKind,
    FaultSpec,
    FaultSpecError,
    check_fault,
    fault_from_fields,
    fault_from_params,
    format_fault_spec,
    parse_fault_spec,
)

__all__ = [
    "FaultError",
    "FaultKind",
    "FaultSpec",
    "FaultSpecError",
    "Plant",
    "PlantError",
    "check_fault",
    "fault_from_fields",
    "fault_from_params",
    "format_fault_spec",
    "parse_fault_spec",
]
