//! Opt-in tracing. The parity tests compare dozens of intermediates with the reference's; a
//! normal forward must not keep them. Each traceable module implements [`Traced::run`] once,
//! recording only when its [`Tape`] is on; its plain `forward` runs with the tape off, and
//! [`Traced::forward_traced`] is derived here, so no module repeats the
//! forward / traced / inner triplet.

/// Whether a forward records its intermediates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tape {
    /// Keep nothing beyond the outputs.
    Off,
    /// Keep every intermediate the module's trace names.
    On,
}

impl Tape {
    /// Whether this tape records.
    pub fn is_on(self) -> bool {
        self == Tape::On
    }

    /// `Some(make())` when recording, without calling `make` otherwise.
    pub fn keep<T>(self, make: impl FnOnce() -> T) -> Option<T> {
        self.is_on().then(make)
    }

    /// Appends a copy of `value` to `log` when recording.
    pub fn push<T: Clone>(self, log: &mut Vec<T>, value: &T) {
        if self.is_on() {
            log.push(value.clone());
        }
    }
}

/// A module whose forward can keep its intermediates.
pub trait Traced {
    /// What the forward takes.
    type Input;
    /// What every forward returns.
    type Output;
    /// The intermediates a traced forward keeps.
    type Trace;

    /// The forward; the trace is `Some` exactly when `tape` is [`Tape::On`].
    fn run(&self, input: Self::Input, tape: Tape) -> (Self::Output, Option<Self::Trace>);

    /// The forward keeping every intermediate.
    fn forward_traced(&self, input: Self::Input) -> (Self::Output, Self::Trace) {
        let (out, trace) = self.run(input, Tape::On);
        (out, trace.expect("a run with the tape on returns its trace"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Doubler;

    impl Traced for Doubler {
        type Input = i32;
        type Output = i32;
        type Trace = Vec<i32>;

        fn run(&self, input: i32, tape: Tape) -> (i32, Option<Vec<i32>>) {
            let mut seen = Vec::new();
            tape.push(&mut seen, &input);
            let out = 2 * input;
            tape.push(&mut seen, &out);
            (out, tape.keep(|| seen))
        }
    }

    #[test]
    fn the_tape_records_only_when_on() {
        assert_eq!(Doubler.run(3, Tape::Off), (6, None));
        assert_eq!(Doubler.forward_traced(3), (6, vec![3, 6]));
        let mut calls = 0;
        assert_eq!(Tape::Off.keep(|| calls += 1), None);
        assert_eq!(calls, 0, "an off tape never builds the trace");
    }
}
