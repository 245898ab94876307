//! The states the store keeps as text columns, as types: a task's, an attempt's, a rollout's and a
//! learning pool's. Stored as the same words the schema's CHECK constraints and older stores use.

use rusqlite::types::{Assign, FromSql, FromSqlError, FromSqlResult, ToSql, ValueRef};

macro_rules! text_state {
    ($(#[$doc:meta])* $name:ident { $($(#[$vdoc:meta])* $variant:ident => $text:literal,)+ }) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum $name {
            $($(#[$vdoc])* $variant,)+
        }

        impl $name {
            /// The word stored in the column.
            pub const fn as_str(self) -> &'static str {
                match self {
                    $($name::$variant => $text,)+
                }
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl ToSql for $name {
            fn to_sql(&self, a: Assign) -> rusqlite::Result<()> {
                self.as_str().to_sql(a)
            }
        }

        impl FromSql for $name {
            fn column_result(value: ValueRef<'_>) -> FromSqlResult<Self> {
                match value.as_str()? {
                    $($text => Ok($name::$variant),)+
                    other => Err(FromSqlError::Other(
                        format!(concat!("{:?} is not a ", stringify!($name)), other).into(),
                    )),
                }
            }
        }
    };
}

text_state! {
    /// Where a task is.
    TaskState {
        /// Waiting for a cell.
        Pending => "pending",
        /// An attempt offered or accepted.
        Assigned => "assigned",
        /// A complete result.
        Done => "done",
        /// An incomplete result: never redone without the manager.
        Incomplete => "incomplete",
        /// No live cell can take it (the reason is stored); pending again when the fleet changes.
        Unassignable => "unassignable",
        /// Its round was cancelled before it started.
        Cancelled => "cancelled",
    }
}

text_state! {
    /// Where one attempt (one offer of a task to one cell) is.
    AttemptState {
        Offered => "offered",
        Accepted => "accepted",
        Refused => "refused",
        /// The cell's status says it is running.
        Started => "started",
        /// Its result is stored.
        Finished => "finished",
        /// Taken back from a cell that left before starting it.
        Superseded => "superseded",
        /// Offered, never answered within the coordinator's `offer_expiry`: closed, the task offered again.
        Expired => "expired",
        /// Withdrawn by the round's cancellation before it started.
        Cancelled => "cancelled",
    }
}

text_state! {
    /// Where a refitted bundle's rollout is.
    RolloutState {
        Canary => "canary",
        Promoted => "promoted",
        RolledBack => "rolled_back",
    }
}

text_state! {
    /// Which learning pool a swab's statistics go to.
    Pool {
        Train => "train",
        HeldOut => "held_out",
    }
}
