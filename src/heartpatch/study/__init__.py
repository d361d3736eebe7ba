"""Studies: one base case, many variants, run as a sweep (SPEC section 10).

``spec``     the study TOML file: schema, variant resolution (base, extends, grids, presets, start_from), the
             cache hashes, the built-in studies (``paper``: the 22 variants of SPEC 10)
``store``    the results directory: finished variants, work directories, failure records, study.json, run.json
``claim``    one writer per variant: the claim file ``variants/<name>.lock`` (pid, start time, host, lease)
``worker``   the process of one variant (``python -m heartpatch.study --worker JOB``), which stops at its next
             step when its runner is gone, on a signal, or when its claim is lost
``runner``   every variant in its own process, on this machine or on a Dask cluster, with a live progress table
"""

from heartpatch.study.runner import (
    StudyFailedError,
    VariantState,
    execute_job,
    make_job,
    progress_table,
    resume_command,
    run_study,
    worker_command,
    worker_main,
)
from heartpatch.study.spec import (
    CASE_SECTIONS,
    ClusterConfig,
    GridSpec,
    PaperValues,
    Study,
    StudyFile,
    StudyMeta,
    Variant,
    VariantSpec,
    VariantTraits,
    builtin_studies,
    deep_merge,
    expand_grid,
    load_study,
    mesh_key,
    nested,
    parse_study,
    read_base_case,
    study_path,
    validate_variants,
    variant_hash,
)
from heartpatch.study.store import (
    RECORD,
    RUN_JSON,
    STUDY_JSON,
    VARIANTS_DIR,
    failure_record,
    finished_record,
    plan_study,
    read_run_json,
    read_study_json,
    variant_dir,
    variant_run,
    work_dir,
    write_study_json,
)

__all__ = [
    "CASE_SECTIONS", "RECORD", "RUN_JSON", "STUDY_JSON", "VARIANTS_DIR", "ClusterConfig", "GridSpec", "PaperValues",
    "Study", "StudyFailedError", "StudyFile", "StudyMeta", "Variant", "VariantSpec", "VariantState", "VariantTraits",
    "builtin_studies", "deep_merge", "execute_job", "expand_grid", "failure_record", "finished_record", "load_study",
    "make_job", "mesh_key", "nested", "parse_study", "plan_study", "progress_table", "read_base_case",
    "read_run_json", "read_study_json", "resume_command", "run_study", "study_path", "validate_variants", "variant_dir",
    "variant_hash", "variant_run", "work_dir", "worker_command", "worker_main", "write_study_json",
]  # fmt: skip
