"""The `sft` click group: global options and the one place that turns errors into exit codes."""

from __future__ import annotations

import sys

import click

import sft
from sft.errors import InputError
from sft_cli.bench import bench_command
from sft_cli.export_sample import export_sample_command
from sft_cli.fit import fit_command
from sft_cli.generate import generate_command
from sft_cli.render import render_command
from sft_cli.template import template_group
from sft_cli.track import track_command
from sft_cli.train import train_command
from sft_cli.view import view_command

__all__ = ["cli"]

# The error policy (sft.pipeline.registry says how methods fail):
# - InputError: the user's input is unusable. One line, exit code 2.
# - click's own usage errors: exit code 2, as click does.
# - anything else is a bug in sft: a short "internal error" line naming the exception, how to get
#   the traceback (--debug), exit code 1.
EXIT_INPUT, EXIT_INTERNAL = 2, 1


class _Group(click.Group):
    def invoke(self, ctx: click.Context):
        debug = bool(ctx.params.get("debug") or (ctx.obj or {}).get("debug"))
        try:
            return super().invoke(ctx)
        except InputError as exc:
            if debug:
                raise
            click.echo(f"Error: {exc}", err=True)
            sys.exit(EXIT_INPUT)
        except (click.exceptions.ClickException, click.exceptions.Exit, click.exceptions.Abort, KeyboardInterrupt, SystemExit):
            raise
        except Exception as exc:
            if debug:
                raise
            name = ctx.invoked_subcommand or "sft"
            click.echo(f"Internal error in `sft {name}`: {type(exc).__name__}: {exc}\n"
                       f"This is a bug in sft, not in your input. Run `sft --debug {name} ...` for the traceback "
                       "and report it.", err=True)
            sys.exit(EXIT_INTERNAL)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(sft.__version__, prog_name="sft")
@click.option("--debug", is_flag=True, help="Show full tracebacks instead of one-line errors.")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """Recover a deformed cloth's 3D shape from one RGB-D view, as a deformed copy of a template mesh.

    \b
    Examples:
      sft fit --example towel --out fit-out
      sft render cloth.obj --camera camera.json --out obs/
      sft fit obs/ --method template --out fit-out
    """
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug


cli.add_command(bench_command)
cli.add_command(export_sample_command)
cli.add_command(fit_command)
cli.add_command(generate_command)
cli.add_command(render_command)
cli.add_command(template_group)
cli.add_command(track_command)
cli.add_command(train_command)
cli.add_command(view_command)

if __name__ == "__main__":  # pragma: no cover
    cli()
