# castex deployments whose code comes from git: the worker clones the repository for
# every run (Prefect's git_clone pull step) instead of using a checkout on its disk.
#   export CASTEX_GIT_URL=https://github.com/you/castex.git   (or file:///srv/git/castex.git)
#   prefect deploy --prefect-file prefect.git.yaml --all
# The worker's Python needs castex's dependencies (`pip install castex` once, or add a
# prefect.deployments.steps.pip_install_requirements step); the run imports castex and
# castex_flows from the clone (its working directory). Same flows as prefect.yaml,
# deployment name suffixed `-git`.
name: castex
prefect-version: 3.9.4

build:
  - prefect.deployments.steps.run_shell_script:
      script: python -m castex_flows.deploy_check CASTEX_GIT_URL

pull:
  - prefect.deployments.steps.git_clone:
      repository: "{{ $CASTEX_GIT_URL }}"

deployments:
  - name: texture-asset-git
    description: Texture one mesh on demand, code cloned from $CASTEX_GIT_URL.
    entrypoint: flows/texture_asset.py:texture_asset
    tags: [castex, "pipeline:texture_asset"]
    parameters:
      resume: true
    work_pool:
      name: castex-pool
      job_variables:
        command: python -m castex_flows.guard  # needs castex installed on the worker (docs/prefect.md)
