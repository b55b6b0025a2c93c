# Prefect deployments for castex: a nightly library run, one asset on demand, and
# the evaluation of a finished library. Nothing here is needed for `castex texture`
# / `castex batch`. How to run them with a server and a process worker: README
# ("Running a library on a Prefect server") and docs/prefect.md. Deployment names
# (texture_library/nightly-library, texture_asset/texture-asset,
# evaluate_library/evaluate-library) are stable: other tools (the Blender add-on) call them.
#
# Environment read by `prefect deploy` (templated once, at deploy time; each deployment's
# build step refuses to deploy, naming the variable, when one it needs is unset):
#   CASTEX_HOME         the castex checkout on the worker's machine (`pip install -e .` there)
#   CASTEX_MANIFEST     the nightly library's manifest (CSV/JSON/YAML)
#   CASTEX_LIBRARY_OUT  the nightly library's output folder (also what evaluate-library reads)
# evaluate-library's ground truth is a run-time parameter, not deploy-time:
#   prefect deployment run evaluate_library/evaluate-library -p reference=/path/to/gt_glbs
# Code from git instead of a checkout on the worker: prefect.git.yaml (a git_clone pull step).
# Every deployment's flow run starts as `python -m castex_flows.guard` (job_variables.command), which runs
# Prefect's engine (`python -m prefect.engine`) as its own child: a SIGTERM to the worker then still ends
# the run at a step boundary with a checkpoint, a manifest and a final state (docs/prefect.md).
name: castex
prefect-version: 3.9.4

# The code is already on the worker's machine (a checkout with `pip install -e .`).
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $CASTEX_HOME }}"

deployments:
  - name: nightly-library
    description: Texture every asset of a manifest every night at 02:00 UTC (threads, $CASTEX_CONCURRENCY at a time, default 2); Failed when any asset failed.
    entrypoint: flows/library.py:texture_library_flow
    tags: [castex, "pipeline:texture_library"]
    build:
      - prefect.deployments.steps.run_shell_script:
          script: python -m castex_flows.deploy_check CASTEX_HOME CASTEX_MANIFEST CASTEX_LIBRARY_OUT
    parameters:
      manifest: "{{ $CASTEX_MANIFEST }}"
      out: "{{ $CASTEX_LIBRARY_OUT }}"
      preset: paper
      overrides: []
      resume: true
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
        active: true
    work_pool:
      name: castex-pool
      job_variables:
        command: python -m castex_flows.guard  # keeps the run's work when the worker gets SIGTERM (docs/prefect.md)
    concurrency_limit: 1

  - name: texture-asset
    description: Texture one mesh on demand (`prefect deployment run texture_asset/texture-asset -p mesh=/abs/mesh.obj -p prompt=... -p out=/abs/out [-p preset=smoke] [-p 'overrides=["stage_1.steps=200"]']`).
    entrypoint: flows/texture_asset.py:texture_asset
    tags: [castex, "pipeline:texture_asset"]
    build:
      - prefect.deployments.steps.run_shell_script:
          script: python -m castex_flows.deploy_check CASTEX_HOME
    parameters:
      resume: true
    work_pool:
      name: castex-pool
      job_variables:
        command: python -m castex_flows.guard  # keeps the run's work when the worker gets SIGTERM (docs/prefect.md)

  - name: evaluate-library
    description: Blender Cycles protocol renders + FID/KID over finished runs (after the nightly library; -p reference=DIR for FID/KID).
    entrypoint: flows/evaluate.py:evaluate_library
    tags: [castex, "pipeline:evaluate_library"]
    build:
      - prefect.deployments.steps.run_shell_script:
          script: python -m castex_flows.deploy_check CASTEX_HOME CASTEX_LIBRARY_OUT
    parameters:
      runs: ["{{ $CASTEX_LIBRARY_OUT }}"]
      out: "{{ $CASTEX_LIBRARY_OUT }}/eval"
    work_pool:
      name: castex-pool
      job_variables:
        command: python -m castex_flows.guard  # keeps the run's work when the worker gets SIGTERM (docs/prefect.md)
