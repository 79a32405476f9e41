"""Stage ``ingest``: validate every participant folder under ``data.raw_dir`` and collect the trials (docs/method.md §2).

In: ``<data.raw_dir>/<participant>/{trials,forces}.csv`` (only read). Out: ``paths.trials`` (one row per trial with
its raw samples) and, always, ``paths.ingest_issues`` (header only when the data is clean).
With ``data.on_invalid: fail`` any problem stops the stage: every problem goes to stderr, the issues file lists
them, no table is written, and the exit status is 1. With ``skip`` the invalid trials are dropped and listed.
"""

from __future__ import annotations

import sys

import typer

from forcelang import io
from forcelang.rawdata import Problem, RawDataError, issues_frame, load_raw
from forcelang.tracking import stage_run


def main() -> None:
    params = io.load_params()
    data, paths = params["data"], params["paths"]
    trials, issues_file = paths["trials"], paths["ingest_issues"]
    with stage_run("ingest", params, keys=["data", "preprocess.duration"]) as run:
        try:
            table, issues = load_raw(data["raw_dir"], on_invalid=data["on_invalid"],
                                     duration=params["preprocess"]["duration"], max_force=data["max_force_newtons"])
        except RawDataError as err:
            io.write_csv(issues_file, issues_frame(err.problems))
            run.log_artifact(issues_file)
            print(err, file=sys.stderr)
            hint = " or set data.on_invalid: skip" if err.skippable and data["on_invalid"] != "skip" else ""
            print(f"ingest: stopped; fix the data{hint} (problems also listed in {issues_file})", file=sys.stderr)
            sys.exit(1)
        io.write_parquet(trials, table)
        io.write_csv(issues_file, issues)
        run.log_artifact(issues_file)
        dropped = issues[["participant", "procedure", "trial"]].drop_duplicates()
        run.log_metrics({
            "participants": table["participant"].nunique(),
            "trials": len(table),
            "samples": int(table["t"].map(len).sum()),
            "issues": len(issues),
            "dropped_trials": len(dropped),
        })
        if len(issues):
            print(f"ingest: skipped invalid data ({len(issues)} problem(s), also listed in {issues_file}):",
                  file=sys.stderr)
            for issue in issues.astype(object).where(issues.notna(), None).itertuples(index=False):
                print(f"  {Problem(issue.file, issue.row, issue.column, issue.problem)}", file=sys.stderr)
        print(f"ingest: {len(table)} trials of {table['participant'].nunique()} participants -> {trials}")


if __name__ == "__main__":
    typer.run(main)
