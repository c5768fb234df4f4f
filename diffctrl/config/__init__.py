"""TOML configs -> validated, frozen run config + parameter pytrees.

A config is a TOML document with sections ``run``, ``plant``, ``disturbance``, ``noise``,
``actuator``, ``observer``, ``controller``, ``reference`` and ``task`` (see
``diffctrl/configs/two_link_paper.toml``, the default).  Jobs may add their own top-level
sections (``tune``, ``sweep``, ...), validated by the job.

Every field is declared once, by its component (:mod:`diffctrl.spec`); this package derives
from those declarations:

* :mod:`~diffctrl.config.schema`: checking values and sections against their fields;
* :mod:`~diffctrl.config.kinds`: the registry of component kinds (the only importer of
  components; plant and controller modules are imported on first use);
* :mod:`~diffctrl.config.sections`: the loop's own sections (run, noise, task; declared with
  :class:`~diffctrl.core.LoopConfig` in :mod:`diffctrl.loopconfig`);
* :mod:`~diffctrl.config.validate`: a raw dict -> the validated config;
* :mod:`~diffctrl.config.build`: validated config -> Loop + LoopParams (through the field
  values, :func:`params_from_values`), :func:`tunable_fields`;
* :mod:`~diffctrl.config.setter`: setting fields on the params pytree (:class:`FieldSetter`, a
  replace by path), the traceable :func:`param_builder`;
* :mod:`~diffctrl.config.load`: TOML files, packaged configs, ``--set``, the CLI's loading;
* :mod:`~diffctrl.config.toml`: :func:`to_toml`.

Every error is a :class:`ConfigError` with a one-line message naming the field and the value.
"""
from diffctrl.config.build import (Sim, build, build_loop, build_params, check_traceable, field_schema, field_values,
                                   get_field, params_from_values, run_dtype, tunable_fields)
from diffctrl.config.setter import FieldSetter, param_builder
from diffctrl.config.kinds import (CONTROLLER_MODULES, PLANT_MODULES, controller_kind, plant_kind,
                                   reference_max_abs, register_controller, register_plant, section_fields)
from diffctrl.config.load import (DEFAULT_CONFIG, apply_overrides, default_config_text, load, load_for_cli,
                                  load_raw, load_raw_for_cli, override_key, packaged_config, packaged_configs,
                                  parse_value, quoted_field_hint, resolve_config)
from diffctrl.config.schema import check_value, validate_section
from diffctrl.config.sections import NOISE, RUN, TASK
from diffctrl.config.toml import to_toml
from diffctrl.config.validate import SECTIONS, constraint_follows_k_a, validate
from diffctrl.errors import ConfigError
from diffctrl.spec import AUTO, BuildContext, ControllerKind, Field, Kind, PlantKind

# The fixed sections' fields by their old names (declared by the components).
from diffctrl.config.kinds import FIXED_KINDS as _KINDS  # noqa: E402

ACTUATOR, OBSERVER = _KINDS["actuator"].fields, _KINDS["observer"].fields
DISTURBANCE, REFERENCE = _KINDS["disturbance"].fields, _KINDS["reference"].fields

__all__ = [
    "ACTUATOR", "AUTO", "BuildContext", "FieldSetter", "CONTROLLER_MODULES", "ConfigError", "ControllerKind", "DEFAULT_CONFIG", "DISTURBANCE", "Field",
    "Kind", "NOISE", "OBSERVER", "PLANT_MODULES", "PlantKind", "REFERENCE", "RUN", "SECTIONS", "Sim", "TASK", "apply_overrides", "build",
    "build_loop", "build_params", "check_traceable", "check_value", "constraint_follows_k_a", "controller_kind",
    "default_config_text", "field_schema", "field_values", "get_field", "load", "load_for_cli", "load_raw", "load_raw_for_cli",
    "override_key", "packaged_config", "packaged_configs", "param_builder", "params_from_values", "parse_value", "plant_kind", "quoted_field_hint",
    "reference_max_abs", "register_controller", "register_plant", "resolve_config", "run_dtype",
    "section_fields", "to_toml", "tunable_fields", "validate", "validate_section",
]
