# Prefect deployments for castex. Nothing here is needed for `castex texture` /
# `castex batch`, which run on Prefect's embedded (ephemeral) API. To run these
# on a schedule with a server and a process worker, see the README
# ("Scheduled runs with a Prefect server").
name: castex
prefect-version: 3.9.4

# The code is already on the worker's machine (a checkout with `pip install -e .`).
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $CASTEX_HOME }}"

deployments:
  - name: nightly-library
    description: Texture every asset of a manifest every night at 02:00 (threads, 2 at a time).
    entrypoint: flows/library.py:texture_library_flow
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
      job_variables: {}
    concurrency_limit: 1

  - name: texture-asset
    description: Texture one mesh on demand (`prefect deployment run texture_asset/texture-asset -p ...`).
    entrypoint: flows/texture_asset.py:texture_asset
    parameters:
      resume: true
    work_pool:
      name: castex-pool
      job_variables: {}

  - name: evaluate-library
    description: Blender Cycles protocol renders + FID/KID over finished runs (after the nightly library).
    entrypoint: flows/evaluate.py:evaluate_library
    parameters:
      runs: ["{{ $CASTEX_LIBRARY_OUT }}"]
      out: "{{ $CASTEX_LIBRARY_OUT }}/eval"
      reference: "{{ $CASTEX_REFERENCE }}"
    work_pool:
      name: castex-pool
      job_variables: {}
