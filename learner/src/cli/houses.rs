//! `learner houses generate`: a generated domain file.

use std::io::Write;

use dialnav_common::env::domain::Domain;
use dialnav_common::env::generate::{GenerateError, GenerateSpec};

use crate::cli::args::GenerateArgs;
use crate::run::error::{LearnerError, write_err};

/// `learner houses generate`: the spec checked, the domain generated (and
/// loaded back by the generator), the file written, one line printed.
pub fn generate(args: &GenerateArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    let spec = GenerateSpec {
        rooms: args.rooms,
        slots: args.slots,
        houses: args.houses,
        topology: args.topology.into(),
        seed: args.seed,
    };
    let text = spec.generate().map_err(|e| match e {
        GenerateError::Range { field, message } => LearnerError::Option {
            option: match field {
                "rooms" => "--rooms",
                "slots" => "--slots",
                _ => "--houses",
            },
            message,
        },
        GenerateError::Invalid(e) => LearnerError::Domain(e),
    })?;
    std::fs::write(&args.out, &text).map_err(write_err(&args.out))?;
    let domain = Domain::from_toml_str(&text, &args.out.display().to_string())?;
    let (n, e) = (domain.num_rooms(), domain.num_entities());
    writeln!(
        out,
        "wrote {}: {n} rooms, {e} entities, {} actions (E + 2N + 2), {} houses",
        args.out.display(),
        e + 2 * n + 2,
        args.houses
    )?;
    Ok(())
}
